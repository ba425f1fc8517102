"""`build_dataset`: the deterministic, resumable tf.data pipeline over one dataset, a mix, or
stages.

Stream of one dataset (a "source"):
  Dataset.counter() (epoch e) -> flat_map: a stateless permutation of the n pairs for (seed, source, e)
  -> map (AUTOTUNE, deterministic): decode PNGs and ground truth, bottom crop, resize with K scaled,
     photometric jitter and flip seeded by (seed, source, e, record index), grayscale.
A weighted mix interleaves sources with `choose_from_datasets`, the choice of element j drawn by
`stateless_categorical` of (seed, stage, j). Stages are batched separately and concatenated, each
but the last cut to `epochs * pairs // batch` batches, so no batch straddles two stages. After
`batch()` a stateless rotation by 0/90/180/270 degrees is applied to each whole batch, seeded by the
batch index.

A pair that fails to load (corrupt pixel data behind a sound PNG header, a file changed since the
scan) is dropped, and its file is named in a warning; too many of them stop the pipeline with an
error naming examples (`_BadPairs`, `DataConfig.max_bad_fraction`). Before any of that,
`plan_stages` decodes a sample of each dataset's files, so a dataset whose every PNG is corrupt
stops before training starts.

Everything is a function of (seed, epoch, index) and the iterator state, so
`tf.train.Checkpoint(iterator= iter(ds))` resumes exactly. With `cache=True` the decoded, resized
pairs of a source are read once and kept (in memory, or in `cache_path`); the epoch's data then
travels through the flat_map input, so an iterator checkpoint holds a copy of the cached source: use
it for datasets that fit in memory.
"""

import dataclasses
from typing import Callable, Dict, List, Optional, Sequence, Set, Tuple

import numpy as np
import tensorflow as tf
from absl import logging

from data_pipeline import augment, decode, records, registry
from data_pipeline.config import DataConfig, parse_data_dirs, parse_mix, parse_stages

GT_KEYS = ("depth_gt", "flow_gt", "flow_valid")
_SALT_MIX = 1_000_003
_SALT_ROTATION = 2_000_003


@dataclasses.dataclass
class StagePlan:
    """One training stage: its sources with weights and scans, and its length.

    Attributes:
      sources: [(name, weight, ScanResult)].
      epochs: epochs of this stage; None for a stage that runs forever (the last one).
      pairs_per_epoch: pairs of one epoch of the stage (the sum over its sources).
    """

    sources: List[Tuple[str, float, records.ScanResult]]
    epochs: Optional[int]
    pairs_per_epoch: int


def _resolve_dirs(config: DataConfig, names: Sequence[str]) -> Dict[str, str]:
    """Maps every dataset name to its root directory (data_dirs entries, else data_dir for a single
    name)."""
    dirs = parse_data_dirs(config.data_dirs)
    unique = sorted(set(names))
    resolved = {}
    for name in unique:
        registry.get_dataset(name)  # an unknown name fails here, listing the known ones
        if name in dirs:
            resolved[name] = dirs[name]
        elif len(unique) == 1 and config.data_dir:
            resolved[name] = config.data_dir
        else:
            raise ValueError(
                f"no directory for dataset {name!r}: set DataConfig.data_dirs='{name}=DIR,...'"
                + ("" if len(unique) > 1 else " or DataConfig.data_dir")
            )
    unused = sorted(set(dirs) - set(unique))
    if unused:
        raise ValueError(
            f"data_dirs names {unused}, which no dataset spec uses (datasets: {unique})"
        )
    return resolved


def plan_stages(config: DataConfig) -> List[StagePlan]:
    """Scans every dataset the config names and lays out the stages.

    Returns:
      [StagePlan]; a config without `stages` gives one endless stage of `config.dataset`.

    Raises:
      ValueError: an unknown dataset name (listing the known ones), a dataset without a directory, a
        dataset with no usable pair, or one with too many files that fail to decode
        (`_decode_sample`).
      FileNotFoundError: from the readers.
    """
    if config.stages:
        specs = [(mix, epochs) for mix, epochs in parse_stages(config.stages)]
        specs[-1] = (specs[-1][0], None)
    else:
        specs = [(parse_mix(config.dataset), None)]
    dirs = _resolve_dirs(config, [name for mix, _ in specs for name, _ in mix])
    scans: Dict[str, records.ScanResult] = {}
    plans = []
    for mix, epochs in specs:
        sources = []
        for name, weight in mix:
            if name not in scans:
                scans[name] = registry.scan_dataset(name, dirs[name], config)
                # `validate="decode"` has decoded every file already; strict mode stops at the first
                # bad file wherever it is met, so an endless stream of failures cannot arise there.
                if config.validate == "header" and not config.strict:
                    _decode_sample(scans[name], config.decode_check_files, config.max_bad_fraction)
                logging.info(
                    "dataset %s: %d pairs in %d sequences, %d skipped, excluded on purpose: %s, %d warning(s)",
                    name,
                    len(scans[name].records),
                    scans[name].num_sequences,
                    len(scans[name].skipped),
                    scans[name].excluded or "none",
                    len(scans[name].warnings),
                )
            sources.append((name, weight, scans[name]))
        plans.append(StagePlan(sources, epochs, sum(len(scan.records) for _, _, scan in sources)))
    return plans


def _files_of(scan: records.ScanResult) -> Dict[str, Tuple[int, int]]:
    """Every file the pairs of a scan read, in record order, with the size of its pair's frames."""
    return {path: record.image_hw for record in scan.records for path in record.files()}


def _examples(bad: Dict[str, str], count: int = 3) -> str:
    return "; ".join(f"{path}: {reason}" for path, reason in list(bad.items())[:count])


def _decode_sample(scan: records.ScanResult, count: int, max_bad_fraction: float) -> None:
    """Decodes `count` files spread evenly over a scan; drops the pairs that use one that fails.

    The header check of the scan passes a PNG whose pixel data is corrupt, and a dataset made only
    of such files would otherwise be found only by tf.data, pair after pair, while training. The
    default 64 KITTI-sized files took 3.5 s on the shared 2-core machine at load 7, once per dataset
    and run.

    Args:
      scan: the scan to check; its `records` and `skipped` are updated in place.
      count: files to decode; 0 checks nothing.
      max_bad_fraction: largest fraction of the sample that may fail.

    Raises:
      ValueError: more than `max_bad_fraction` of the sample fails to decode, or no pair is left.
    """
    files = _files_of(scan)
    paths = list(files)
    count = min(count, len(paths))
    if count == 0:
        return
    picks = sorted({int(i) for i in np.linspace(0, len(paths) - 1, count).round()})
    bad = {}
    for i in picks:
        reason = decode.file_error(paths[i], files[paths[i]])
        if reason:
            bad[paths[i]] = reason
    if not bad:
        return
    if len(bad) > max_bad_fraction * len(picks):
        raise ValueError(
            f"dataset {scan.name!r} at {scan.root}: {len(bad)} of the {len(picks)} files decoded as a sample cannot "
            f"be decoded, more than max_bad_fraction={max_bad_fraction:g} of them, e.g. {_examples(bad)}; their "
            "headers are sound, so the pixel data is corrupt (`dfpnet-data inspect --validate=decode` lists every "
            "bad file)"
        )
    for path, reason in bad.items():
        logging.warning("skipping %s: %s", path, reason)
        scan.skipped.append(records.Skipped(path, reason))
    scan.records = [r for r in scan.records if not bad.keys() & set(r.files())]
    if not scan.records:
        raise ValueError(
            f"dataset {scan.name!r} at {scan.root}: no pair is left without a file that fails to "
            f"decode, e.g. {_examples(bad)}"
        )


class _BadPairs:
    """The pairs of one source that failed to load while training: names their files, says when to
    stop.

    `report` runs (through `tf.py_function`) only for a pair that failed, so a sound dataset never
    calls it. Its record of bad files lives in Python and is not part of an iterator checkpoint:
    after a resume the same files are found, and named, again.

    Once it has decided to stop, the stop message also goes into a lookup table that the graph reads
    first (`stop_message`), so the pairs tf.data goes on prefetching fail without calling Python
    again. A py_function still waiting for the GIL when the interpreter shuts down never gets it,
    and the iterator's destructor then waits for it forever: a script that ended with this error
    hung at exit.

    Args:
      scan: the source's scan.
      max_bad_fraction: largest fraction of the source's files that may fail before the pipeline
        stops.
      strict: stop at the first pair that fails.
    """

    def __init__(self, scan: records.ScanResult, max_bad_fraction: float, strict: bool):
        self._scan = scan
        self._max_bad_fraction = max_bad_fraction
        self._strict = strict
        self._num_files = len(_files_of(scan))
        self._bad: Dict[str, str] = {}
        self._failed: Set[int] = set()
        self._stop = ""
        # A lookup table, not a tf.Variable: a variable made under a distribution strategy's scope
        # would be mirrored, a table is one resource on the host, as the input pipeline is.
        self._stopped = tf.lookup.experimental.MutableHashTable(
            tf.int64, tf.string, default_value=""
        )

    def stop_message(self) -> tf.Tensor:
        """The stop message once `report` has decided to stop, else the empty string (read in the
        graph)."""
        return self._stopped.lookup(tf.constant(0, tf.int64))

    def report(self, index) -> Tuple[bool, str]:
        """Logs pair `index` the first time it fails; returns (stop, the one-line error when
        stopping)."""
        if self._stop:
            # tf.data may still be making the elements it prefetched when the error is raised.
            return True, self._stop
        index = int(index)
        record = self._scan.records[index]
        if index not in self._failed:
            self._failed.add(index)
            errors = decode.pair_errors(record)
            self._bad.update((path, reason) for path, reason in errors if path not in self._bad)
            logging.warning(
                "dataset %s: skipping the pair %s -> %s: %s (%d of %d files fail so far; more than "
                "max_bad_fraction=%g of them stop the run)",
                self._scan.name,
                record.image_t,
                record.image_t1,
                _examples(dict(errors)),
                len(self._bad),
                self._num_files,
                self._max_bad_fraction,
            )
        self._stop = self._stop_message()
        if self._stop:
            logging.error("%s", self._stop)
            self._stopped.insert(tf.constant(0, tf.int64), tf.constant(self._stop))
        return bool(self._stop), self._stop

    def _stop_message(self) -> str:
        where = f"dataset {self._scan.name!r} at {self._scan.root}"
        if self._strict:
            path, reason = next(iter(self._bad.items()))
            return f"{path}: {reason} (strict mode; set strict=False to skip such files)"
        if len(self._bad) > self._max_bad_fraction * self._num_files:
            return (
                f"{where}: {len(self._bad)} of its {self._num_files} files cannot be decoded, more than "
                f"max_bad_fraction={self._max_bad_fraction:g} of them, e.g. {_examples(self._bad)}"
            )
        if len(self._failed) == len(self._scan.records):
            return (
                f"{where}: none of its {len(self._failed)} pairs loads, e.g. {_examples(self._bad)}"
            )
        return ""


def _skip_bad_pairs(
    keys: tf.data.Dataset, make: Callable, index_of: Callable, bad_pairs: _BadPairs
) -> tf.data.Dataset:
    """`keys.map(make)` that drops each element whose making fails, and reports it to `bad_pairs`.

    tf.data's own `ignore_errors` names neither the file nor the count and, over an endless stream
    whose every element fails, never returns. Here every element is made inside a one-element
    dataset of its own: when making it fails, that dataset is empty and a marker takes its place,
    which carries the record index to `bad_pairs.report`; the report may stop the pipeline with an
    error.

    Args:
      keys: dataset of tuples, the arguments of `make`.
      make: `make(*key) -> element`.
      index_of: `index_of(*key)` -> the record index of the element.
      bad_pairs: the source's `_BadPairs`.

    Returns:
      The dataset of made elements, in the order of `keys`.
    """

    def attempt(*key):
        made = tf.data.Dataset.from_tensors(key).map(lambda *k: (True, make(*k))).ignore_errors()
        blank = tf.nest.map_structure(
            lambda spec: tf.zeros([d or 0 for d in spec.shape], spec.dtype), made.element_spec[1]
        )
        marker = tf.data.Dataset.from_tensors((False, blank))
        index = index_of(*key)
        return made.concatenate(marker).take(1).map(lambda ok, element: (ok, index, element))

    def check(ok, index, element):
        def ask_python():
            return tuple(tf.py_function(bad_pairs.report, [index], [tf.bool, tf.string]))

        def report():
            known = bad_pairs.stop_message()
            stop, message = tf.cond(
                tf.strings.length(known) > 0, lambda: (tf.constant(True), known), ask_python
            )
            with tf.control_dependencies([tf.debugging.Assert(tf.logical_not(stop), [message])]):
                return tf.identity(ok)

        return tf.cond(ok, lambda: ok, report), element

    # Block length 1 over one-element datasets keeps the order of `keys`.
    attempted = keys.interleave(
        attempt,
        cycle_length=tf.data.AUTOTUNE,
        block_length=1,
        num_parallel_calls=tf.data.AUTOTUNE,
        deterministic=True,
    )

    # Named functions, not two lambdas on one line: AutoGraph finds a lambda's source by its line
    # and cannot tell two there apart (it warns and runs them unconverted).
    def kept(ok, element):
        del element
        return ok

    def payload(ok, element):
        del ok
        return element

    return attempted.map(check).filter(kept).map(payload)


def _gt_keys(scan: records.ScanResult) -> List[str]:
    keys = []
    if scan.depth_format:
        keys.append("depth_gt")
    if scan.flow_format:
        keys += ["flow_gt", "flow_valid"]
    return keys


def _tables(scan: records.ScanResult) -> Dict[str, tf.Tensor]:
    """The records of a scan as constant tensors indexed by record number."""
    recs = scan.records
    return {
        "image_t": tf.constant([r.image_t for r in recs]),
        "image_t1": tf.constant([r.image_t1 for r in recs]),
        "K": tf.constant(np.stack([r.K_matrix() for r in recs]), tf.float32),
        "hw": tf.constant([r.image_hw for r in recs], tf.int32),
        "depth_gt": tf.constant([r.depth_gt for r in recs]),
        "depth_scale": tf.constant([r.depth_scale for r in recs], tf.float32),
        "flow_gt": tf.constant([r.flow_gt for r in recs]),
        "flow_invalid": tf.constant([r.flow_invalid for r in recs]),
    }


def _loader(scan: records.ScanResult, config: DataConfig, gt_keys: Sequence[str]):
    """Returns `load(index) -> element` decoding, cropping and resizing record `index`
    (no randomness).

    The resized frames are rounded to 1/255 steps so that the cached and the streamed pipelines
    yield identical bits (the cache stores uint8); the images were 8-bit to begin with.
    """
    tables = _tables(scan)
    own = set(_gt_keys(scan))

    def load(index):
        rgb_t = decode.read_rgb(tables["image_t"][index])
        rgb_t1 = decode.read_rgb(tables["image_t1"][index])
        hw = tables["hw"][index]
        tf.debugging.assert_equal(
            tf.shape(rgb_t),
            tf.shape(rgb_t1),
            message=(
                "the two frames of a pair differ in size (they changed on disk since the scan)"
            ),
        )
        element = {
            "rgb": tf.image.convert_image_dtype(tf.concat([rgb_t, rgb_t1], -1), tf.float32),
            "K": tables["K"][index],
        }
        if "depth_gt" in own:
            element["depth_gt"] = decode.read_depth(
                tables["depth_gt"][index], tables["depth_scale"][index], hw, scan.depth_format
            )
        if "flow_gt" in own:
            element["flow_gt"], element["flow_valid"] = decode.read_flow(
                tables["flow_gt"][index], tables["flow_invalid"][index], hw, scan.flow_format
            )
        element = augment.crop_bottom(element, scan.crop_bottom)
        element = augment.resize(element, config.height, config.width)
        element["rgb"] = tf.round(element["rgb"] * 255.0) / 255.0
        # Keys another source of the same stream has but this one lacks: zeros mean "no ground
        # truth".
        for key in gt_keys:
            if key not in element:
                channels = 2 if key == "flow_gt" else 1
                element[key] = tf.zeros([config.height, config.width, channels], tf.float32)
        return element

    return load


def _augmenter(config: DataConfig):
    """Returns `apply(element, seed)`: photometric jitter and flip (if enabled), then grayscale."""

    def apply(element, seed):
        if config.augment:
            seeds = tf.random.experimental.stateless_split(seed, 2)
            element = augment.photometric(
                element,
                seeds[0],
                config.photometric_prob,
                config.brightness,
                config.contrast,
                config.saturation,
                config.hue,
            )
            element = augment.random_flip(element, seeds[1], config.flip_prob)
        return augment.to_network_input(element)

    return apply


def _permutation(n, base_seed, epoch, shuffle):
    """The order of epoch `epoch`: a stateless permutation of range(n), or range(n) without
    shuffling."""
    if not shuffle:
        return tf.range(n)
    seed = tf.random.experimental.stateless_fold_in(base_seed, epoch)
    return tf.argsort(tf.random.stateless_uniform([n], seed=seed), stable=True)


def _source_stream(scan, config, base_seed, gt_keys) -> tf.data.Dataset:
    """Endless stream of one source's elements, epoch after epoch (unbatched)."""
    n = len(scan.records)
    load = _loader(scan, config, gt_keys)
    apply = _augmenter(config)
    base_seed = tf.constant(base_seed, tf.int64)

    def element_seed(epoch, index):
        return tf.random.experimental.stateless_fold_in(
            tf.random.experimental.stateless_fold_in(base_seed, epoch), tf.cast(index, tf.int64)
        )

    bad_pairs = _BadPairs(scan, config.max_bad_fraction, config.strict)
    if not config.cache:

        def epoch_indices(epoch):
            order = tf.cast(_permutation(n, base_seed, epoch, config.shuffle), tf.int64)
            return tf.data.Dataset.from_tensor_slices((tf.fill([n], epoch), order))

        stream = tf.data.Dataset.counter().flat_map(epoch_indices)
        return _skip_bad_pairs(
            stream,
            lambda epoch, index: apply(load(index), element_seed(epoch, index)),
            lambda epoch, index: index,
            bad_pairs,
        )

    def load_uint8(index):
        element = load(index)
        element["rgb"] = tf.cast(tf.round(element["rgb"] * 255.0), tf.uint8)
        return index, element

    loaded = _skip_bad_pairs(tf.data.Dataset.range(n), load_uint8, lambda index: index, bad_pairs)
    loaded = loaded.cache(config.cache_path).batch(n)

    def epoch_elements(data, epoch):
        indices, elements = data
        # `indices` is range(n) unless a file failed to decode; permute positions, seed by record
        # index.
        positions = _permutation(tf.shape(indices)[0], base_seed, epoch, config.shuffle)
        picked = {key: tf.gather(value, positions) for key, value in elements.items()}
        return tf.data.Dataset.from_tensor_slices(
            (tf.fill(tf.shape(positions), epoch), tf.gather(indices, positions), picked)
        )

    def finish(epoch, index, element):
        element = dict(element)
        element["rgb"] = tf.cast(element["rgb"], tf.float32) / 255.0
        return apply(element, element_seed(epoch, index))

    stream = tf.data.Dataset.zip((loaded.repeat(), tf.data.Dataset.counter())).flat_map(
        epoch_elements
    )
    return stream.map(finish, num_parallel_calls=tf.data.AUTOTUNE, deterministic=True)


def _stage_stream(
    stage: StagePlan, stage_index: int, config: DataConfig, seed: int, gt_keys
) -> tf.data.Dataset:
    """Unbatched endless stream of a stage: one source, or a stateless weighted choice among
    several."""
    streams = [
        _source_stream(scan, config, [seed, stage_index * 1000 + i], gt_keys)
        for i, (_, _, scan) in enumerate(stage.sources)
    ]
    if len(streams) == 1:
        return streams[0]
    logits = tf.math.log(tf.constant([[w for _, w, _ in stage.sources]], tf.float32))
    mix_seed = tf.constant([seed, _SALT_MIX + stage_index], tf.int64)
    choices = tf.data.Dataset.counter().map(
        lambda j: tf.random.stateless_categorical(
            logits, 1, seed=tf.random.experimental.stateless_fold_in(mix_seed, j), dtype=tf.int64
        )[0, 0]
    )
    return tf.data.Dataset.choose_from_datasets(streams, choices, stop_on_empty_dataset=True)


def pairs_per_epoch_of(plans: Sequence[StagePlan]) -> int:
    """Pairs per epoch reported for a plan.

    One stage: its pairs per epoch. Several: the epoch-weighted mean `sum(e_s n_s) / sum(e_s)` over
    the finite stages, so that `total_epochs * pairs_per_epoch / batch` steps cover the whole
    schedule.
    """
    finite = [p for p in plans if p.epochs is not None]
    if not finite:
        return plans[0].pairs_per_epoch
    epochs = sum(p.epochs for p in finite) + 1  # the endless last stage counts one epoch per pass
    pairs = sum(p.epochs * p.pairs_per_epoch for p in finite) + plans[-1].pairs_per_epoch
    return int(round(pairs / epochs))


def build_dataset(
    config: DataConfig, batch_size: int, seed: int = 0, plans: Optional[Sequence[StagePlan]] = None
) -> Tuple[tf.data.Dataset, int]:
    """Builds the training input pipeline.

    Args:
      config: DataConfig.
      batch_size: global batch size (`drop_remainder=True`).
      seed: integer seed; with the epoch and element index it fixes the order and every
        augmentation.
      plans: optional result of `plan_stages(config)`, to avoid scanning twice.

    Returns:
      (dataset, pairs_per_epoch). The dataset is infinite and yields dicts: `image` [B, H, W, 2],
      `rgb` [B, H, W, 6], `K` [B, 3, 3], plus `depth_gt` [B, H, W, 1], `flow_gt` [B, H, W, 2] and
      `flow_valid` [B, H, W, 1] when any dataset of the plan has them (zeros = no ground truth).
      Rotated batches have H and W swapped. `pairs_per_epoch` is defined by `pairs_per_epoch_of`.

    Raises:
      ValueError: bad batch size, unknown dataset (listing the known names), a dataset with no pair.
      FileNotFoundError: a missing dataset directory or calibration file.
    """
    if not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size={batch_size!r}: expected a positive integer")
    plans = list(plans) if plans is not None else plan_stages(config)
    gt_keys = [
        k for k in GT_KEYS if any(k in _gt_keys(scan) for p in plans for _, _, scan in p.sources)
    ]
    batched = None
    for index, stage in enumerate(plans):
        stage_ds = _stage_stream(stage, index, config, seed, gt_keys).batch(
            batch_size, drop_remainder=True
        )
        if stage.epochs is not None:
            steps = stage.epochs * stage.pairs_per_epoch // batch_size
            if steps < 1:
                raise ValueError(
                    f"stage {index} ({[n for n, _, _ in stage.sources]}) has "
                    f"{stage.pairs_per_epoch} pairs x {stage.epochs} epochs, fewer than one batch "
                    f"of {batch_size}"
                )
            stage_ds = stage_ds.take(steps)
        batched = stage_ds if batched is None else batched.concatenate(stage_ds)
    if config.augment and config.rotate_prob > 0.0:
        rotation_seed = tf.constant([seed, _SALT_ROTATION], tf.int64)
        batched = batched.enumerate().map(
            lambda step, batch: augment.random_rotation(
                batch,
                tf.random.experimental.stateless_fold_in(rotation_seed, step),
                config.rotate_prob,
            ),
            num_parallel_calls=tf.data.AUTOTUNE,
            deterministic=True,
        )
    options = tf.data.Options()
    options.deterministic = True
    # The bad-pair report (`_BadPairs`) is a py_function, which tf.data counts as state it cannot
    # save; its state is meant to be rebuilt after a resume, so an iterator checkpoint leaves it
    # out.
    options.experimental_external_state_policy = tf.data.experimental.ExternalStatePolicy.IGNORE
    batched = batched.with_options(options).prefetch(tf.data.AUTOTUNE)
    return batched, pairs_per_epoch_of(plans)
