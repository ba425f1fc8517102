"""The `video` dataset: videos and frame folders, the frame cache, intrinsics, frame selection,
static pairs.

Fixtures are written here: 64x128 clips of a sliding random texture (MJPG in .avi, whose duplicated
frames decode to identical pixels), frame folders, truncated files.
"""

import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest
from support import fixtures as fx

from data_pipeline import DataConfig, scan_dataset, video
from dfpnet_tf import formats

HW = (64, 128)
FOV90_K = np.array(
    [[64.0, 0.0, 63.5], [0.0, 64.0, 31.5], [0.0, 0.0, 1.0]]
)  # (128 / 2) / tan(45 deg) = 64


def _texture(seed=0, width=200):
    return np.random.default_rng(seed).integers(0, 256, (HW[0], width, 3), dtype=np.uint8)


def _frames(shifts, seed=0):
    """BGR frames of one texture seen at horizontal offsets `shifts` (equal shifts give equal
    frames)."""
    texture = _texture(seed)
    return [np.ascontiguousarray(texture[:, s : s + HW[1]]) for s in shifts]


def _write_clip(path, frames, fps=30.0, fourcc="MJPG"):
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (HW[1], HW[0]))
    assert writer.isOpened(), path
    for frame in frames:
        writer.write(frame)
    writer.release()
    return str(path)


def _clip(tmp_path, count=6, name="clip.avi", **kwargs):
    return _write_clip(tmp_path / name, _frames([4 * i for i in range(count)]), **kwargs)


def _config(tmp_path, **kwargs):
    values = dict(dataset="video", fov_deg=90.0, video_cache_dir=str(tmp_path / "cache"))
    values.update(kwargs)
    return DataConfig(**values)


def _decode_all(path):
    """Every frame OpenCV decodes from `path` (the oracle for the cached frames)."""
    capture = cv2.VideoCapture(path)
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def _names(scan):
    return [(os.path.basename(r.image_t), os.path.basename(r.image_t1)) for r in scan.records]


def _entries(cache):
    return sorted(os.listdir(cache)) if os.path.isdir(cache) else []


def test_video_file_gives_consecutive_pairs_of_cached_source_frames_with_fov_K(tmp_path):
    clip = _clip(tmp_path, count=6)
    scan = scan_dataset("video", clip, _config(tmp_path))
    assert _names(scan) == [(f"frame_{i:06d}.png", f"frame_{i + 1:06d}.png") for i in range(5)]
    assert scan.num_sequences == 1 and not scan.skipped and not scan.warnings and not scan.excluded
    assert {r.sequence for r in scan.records} == {"clip.avi"} and {
        r.image_hw for r in scan.records
    } == {HW}
    np.testing.assert_allclose(scan.records[0].K_matrix(), FOV90_K, rtol=0, atol=1e-12)
    decoded = _decode_all(clip)
    cached = [cv2.imread(r.image_t) for r in scan.records] + [cv2.imread(scan.records[-1].image_t1)]
    assert len(decoded) == 6 and all(np.array_equal(a, b) for a, b in zip(cached, decoded))
    # The cache lives in video_cache_dir, not beside the clip.
    assert os.listdir(tmp_path / "cache") == [
        os.path.basename(os.path.dirname(scan.records[0].image_t))
    ]
    assert sorted(os.listdir(tmp_path)) == ["cache", "clip.avi"]


def test_second_scan_reuses_the_cache_and_a_changed_source_is_decoded_again(tmp_path, monkeypatch):
    clip = _clip(tmp_path, count=6)
    first = scan_dataset("video", clip, _config(tmp_path))

    def refuse(*args):
        raise AssertionError("decoded again although the cache is valid")

    with monkeypatch.context() as patch:
        patch.setattr(video, "_decode_video", refuse)
        again = scan_dataset("video", clip, _config(tmp_path))
    assert again.records == first.records
    _write_clip(
        clip, _frames([0, 5, 10, 15])
    )  # the same name, another recording: size and mtime change
    changed = scan_dataset("video", clip, _config(tmp_path))
    assert (
        len(changed.records) == 3 and len(_entries(tmp_path / "cache")) == 1
    )  # replaced, not beside


def test_an_interrupted_decode_leaves_no_entry_and_its_leftovers_are_removed(tmp_path, monkeypatch):
    clip = _clip(tmp_path, count=6)
    cache = tmp_path / "cache"
    written = []
    real_write = video._write_png

    def interrupted(path, image):
        if len(written) == 2:
            raise KeyboardInterrupt
        written.append(path)
        real_write(path, image)

    with monkeypatch.context() as patch:
        patch.setattr(video, "_write_png", interrupted)
        with pytest.raises(KeyboardInterrupt):
            scan_dataset("video", clip, _config(tmp_path))
    assert len(written) == 2 and _entries(cache) == []
    # A process killed mid-decode leaves its temporary directory: the next decode removes it.
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    entry = video.entry_dir(str(cache), clip, 1)
    leftover = cache / f".{os.path.basename(entry)}.tmp-{int(dead.stdout)}-abc"
    leftover.mkdir()
    (leftover / "frame_000000.png").write_bytes(b"half")
    scan = scan_dataset("video", clip, _config(tmp_path))
    assert len(scan.records) == 5 and _entries(cache) == [os.path.basename(entry)]


@pytest.mark.parametrize("xdg", [True, False])
def test_default_cache_is_the_users_cache_directory(tmp_path, monkeypatch, xdg):
    (tmp_path / "videos").mkdir()
    clip = _clip(tmp_path / "videos", count=3)
    home = tmp_path / "home"
    monkeypatch.setenv("HOME", str(home))
    if xdg:
        monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
        expected = tmp_path / "xdg" / "dfpnet-tf" / "video"
    else:
        monkeypatch.delenv("XDG_CACHE_HOME", raising=False)
        expected = home / ".cache" / "dfpnet-tf" / "video"
    scan = scan_dataset("video", clip, _config(tmp_path, video_cache_dir=""))
    assert os.path.dirname(os.path.dirname(scan.records[0].image_t)) == str(expected)
    assert os.listdir(tmp_path / "videos") == ["clip.avi"]


def test_png_frame_folder_is_read_in_place_in_natural_name_order(tmp_path):
    folder = tmp_path / "frames"
    for i, frame in enumerate(_frames([3 * i for i in range(11)]), start=1):
        fx.write_png(str(folder / f"frame_{i}.png"), frame[..., ::-1])
    scan = scan_dataset("video", str(folder), _config(tmp_path))
    assert _names(scan) == [(f"frame_{i}.png", f"frame_{i + 1}.png") for i in range(1, 11)]
    assert all(os.path.dirname(r.image_t) == str(folder) for r in scan.records)
    assert scan.records[0].sequence == "frames" and scan.num_sequences == 1


def test_jpg_frame_folder_is_converted_to_png_in_the_cache(tmp_path):
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, frame in enumerate(_frames([0, 6, 12])):
        assert cv2.imwrite(str(folder / f"{i:03d}.jpg"), frame)
    scan = scan_dataset("video", str(folder), _config(tmp_path))
    assert _names(scan) == [
        ("frame_000000.png", "frame_000001.png"),
        ("frame_000001.png", "frame_000002.png"),
    ]
    assert os.path.dirname(scan.records[0].image_t).startswith(str(tmp_path / "cache"))
    assert np.array_equal(cv2.imread(scan.records[1].image_t1), cv2.imread(str(folder / "002.jpg")))
    assert sorted(os.listdir(folder)) == ["000.jpg", "001.jpg", "002.jpg"]


def test_folder_of_several_reads_each_video_and_frame_folder_as_a_sequence(tmp_path):
    root = tmp_path / "footage"
    root.mkdir()
    _write_clip(root / "b_clip.avi", _frames([0, 4, 8]))
    for i, frame in enumerate(_frames([0, 5, 10, 15], seed=1)):
        fx.write_png(str(root / "a_frames" / f"{i:04d}.png"), frame[..., ::-1])
    (root / "notes.txt").write_text("recorded on the A9\n")
    (root / "empty").mkdir()
    scan = scan_dataset("video", str(root), _config(tmp_path))
    assert [r.sequence for r in scan.records] == ["a_frames"] * 3 + ["b_clip.avi"] * 2
    assert scan.num_sequences == 2
    assert scan.excluded == {"files that are neither a video nor a frame (by extension)": 1}
    assert [(s.path, s.reason.split(" (")[0]) for s in scan.skipped] == [
        (str(root / "empty"), "folder holds no frame")
    ]


def test_truncated_video_warns_with_both_frame_counts_and_keeps_the_decoded_frames(tmp_path):
    clip = _clip(tmp_path, count=10)
    fx.truncate(clip)
    decoded = len(_decode_all(clip))
    assert 2 <= decoded < 10  # what OpenCV itself makes of the file
    scan = scan_dataset("video", clip, _config(tmp_path))
    assert len(scan.records) == decoded - 1 and not scan.skipped
    assert scan.warnings == [
        f"{clip}: the container reports 10 frames (CAP_PROP_FRAME_COUNT) but {decoded} decode: "
        f"the file is truncated or corrupt; the {decoded} decoded frames are used"
    ]
    assert (
        scan_dataset("video", clip, _config(tmp_path)).warnings == scan.warnings
    )  # from the cache too


def test_unusable_videos_are_skipped_with_their_reason_or_raise_when_strict(tmp_path):
    root = tmp_path / "footage"
    root.mkdir()
    unopenable = _write_clip(root / "cut.mp4", _frames([0, 4, 8, 12]), fourcc="mp4v")
    fx.truncate(unopenable)  # an mp4 keeps its index at the end: the first half does not open
    single = _write_clip(root / "single.avi", _frames([0]))
    _write_clip(root / "sound.avi", _frames([0, 4, 8]))
    scan = scan_dataset("video", str(root), _config(tmp_path))
    assert [r.sequence for r in scan.records] == ["sound.avi"] * 2 and scan.num_sequences == 3
    assert [(s.path, s.reason) for s in scan.skipped] == [
        (
            unopenable,
            "OpenCV cannot open it as a video (an unknown format, or a corrupt or truncated file)",
        ),
        (single, "1 decodable frame(s) (the container reports 1); a pair needs at least 2"),
    ]
    with pytest.raises(ValueError, match="no usable pair among 1 sequence"):
        scan_dataset("video", single, _config(tmp_path))
    with pytest.raises(ValueError, match="cut.mp4: OpenCV cannot open it as a video .*strict mode"):
        scan_dataset("video", str(root), _config(tmp_path, strict=True))


def test_missing_intrinsics_is_one_line_naming_both_options_before_any_decode(tmp_path):
    clip = _clip(tmp_path, count=3)
    with pytest.raises(ValueError) as error:
        scan_dataset("video", clip, _config(tmp_path, fov_deg=0.0))
    assert str(error.value) == (
        "dataset 'video' needs the camera intrinsics: set --data=intrinsics=FILE (a 3x3 K or "
        "one line 'fx fy cx cy', pixels of the source frames) or --data=fov_deg=N "
        "(horizontal field of view)"
    )
    assert not (tmp_path / "cache").exists()


@pytest.mark.parametrize(
    "text",
    ["# K of the dashcam, 128x64\n100 0 60.5\n0 101.5 30\n0 0 1\n", "100, 101.5, 60.5, 30\n"],
)
def test_intrinsics_file_as_3x3_or_one_line_takes_precedence_over_fov(tmp_path, text):
    clip = _clip(tmp_path, count=3)
    (tmp_path / "K.txt").write_text(text)
    scan = scan_dataset(
        "video", clip, _config(tmp_path, intrinsics=str(tmp_path / "K.txt"), fov_deg=90.0)
    )
    np.testing.assert_array_equal(
        scan.records[0].K_matrix(), [[100, 0, 60.5], [0, 101.5, 30], [0, 0, 1]]
    )


@pytest.mark.parametrize(
    "text, message",
    [
        (
            "100 101 60 30 1\n",
            r"K.txt holds 5 numbers; expected 9 numbers \(a row-major 3x3 K\), 4 \(fx fy cx cy\)",
        ),
        (
            "100 0 60\n0 100 30\n0 1 1\n",
            r"K has the rows \[0.0, 100.0, 30.0\] and \[0.0, 1.0, 1.0\]; expected",
        ),
        ("100 100 60 thirty\n", "K.txt line 1: 'thirty' is not a number"),
        (
            "-100 100 60 30\n",
            "fx=-100.0, fy=100.0, cx=60.0, cy=30.0; expected finite numbers with fx > 0",
        ),
        (
            "1000 1000 960 540\n",
            r"principal point \(960, 540\) lies outside the 128x64 \(width x height\) frames of "
            r".*clip.avi; expected K in pixels of the source frames",
        ),
    ],
)
def test_bad_intrinsics_files_say_what_they_hold(tmp_path, text, message):
    clip = _clip(tmp_path, count=3)
    (tmp_path / "K.txt").write_text(text)
    with pytest.raises(ValueError, match=message):
        scan_dataset("video", clip, _config(tmp_path, intrinsics=str(tmp_path / "K.txt")))
    with pytest.raises(
        FileNotFoundError, match="file .*nothing.txt not found; expected the camera intrinsics"
    ):
        scan_dataset("video", clip, _config(tmp_path, intrinsics=str(tmp_path / "nothing.txt")))


@pytest.mark.parametrize("selection", [{"frame_stride": 3}, {"target_fps": 10.0}])
def test_frame_stride_or_target_fps_uses_every_third_frame_of_a_30_fps_clip(tmp_path, selection):
    clip = _clip(tmp_path, count=8, fps=30.0)
    scan = scan_dataset("video", clip, _config(tmp_path, **selection))
    assert _names(scan) == [
        ("frame_000000.png", "frame_000003.png"),
        ("frame_000003.png", "frame_000006.png"),
    ]
    assert _entries(tmp_path / "cache")[0].endswith("-step3")
    assert sorted(os.listdir(os.path.dirname(scan.records[0].image_t))) == [
        "frame_000000.png",
        "frame_000003.png",
        "frame_000006.png",
        "manifest.json",
        "thumbs.npz",
    ]


def test_frame_stride_on_a_folder_and_target_fps_refused_there(tmp_path):
    folder = tmp_path / "frames"
    for i, frame in enumerate(_frames([2 * i for i in range(5)])):
        fx.write_png(str(folder / f"{i:02d}.png"), frame[..., ::-1])
    scan = scan_dataset("video", str(folder), _config(tmp_path, frame_stride=2))
    assert _names(scan) == [("00.png", "02.png"), ("02.png", "04.png")]
    with pytest.raises(
        ValueError,
        match=f"target_fps=10 needs the frame rate of the source, which the frame folder "
        f"{folder} does not record; set frame_stride=N",
    ):
        scan_dataset("video", str(folder), _config(tmp_path, target_fps=10.0))


def test_duplicated_frames_are_excluded_as_static_pairs_and_counted(tmp_path):
    clip = _write_clip(tmp_path / "stop.avi", _frames([0, 0, 6, 12, 12, 12, 18]))
    scan = scan_dataset("video", clip, _config(tmp_path))
    assert _names(scan) == [
        ("frame_000001.png", "frame_000002.png"),
        ("frame_000002.png", "frame_000003.png"),
        ("frame_000005.png", "frame_000006.png"),
    ]
    assert scan.excluded == {"static pairs (mean |I_t - I_t+1| < 0.01, grey in [0, 1] at 64x36)": 3}
    assert len(scan_dataset("video", clip, _config(tmp_path, skip_static=False)).records) == 6


def test_static_threshold_is_the_mean_grey_difference_in_0_1_at_64x36():
    dark, light = np.full(HW + (3,), 100, np.uint8), np.full(HW + (3,), 151, np.uint8)
    assert video.thumbnail(dark).shape == (36, 64)
    assert video.mean_abs_diff(video.thumbnail(dark), video.thumbnail(light)) == pytest.approx(
        51 / 255, abs=1e-12
    )
    half = dark.copy()
    half[:, :64] = 151
    assert video.mean_abs_diff(video.thumbnail(dark), video.thumbnail(half)) == pytest.approx(
        0.1, abs=1e-12
    )


def test_intrinsics_from_fov_centres_the_principal_point():
    np.testing.assert_allclose(formats.intrinsics_from_fov(90.0, *HW), FOV90_K, rtol=0, atol=1e-12)
    K = formats.intrinsics_from_fov(60.0, 720, 1280)
    assert K[0, 0] == pytest.approx(640 * 3**0.5) and (K[0, 2], K[1, 2]) == (639.5, 359.5)


@pytest.mark.parametrize(
    "field, value, message",
    [
        (
            "fov_deg",
            180.0,
            r"fov_deg=180.0: expected a horizontal field of view in degrees in \(0, 180\)",
        ),
        ("fov_deg", float("nan"), "fov_deg=nan: expected a horizontal field of view"),
        ("frame_stride", 0, "frame_stride=0: expected an integer >= 1"),
        ("target_fps", -5.0, "target_fps=-5.0: expected a frame rate > 0, or 0"),
        ("target_fps", float("inf"), "DataConfig.target_fps must be a finite number; received inf"),
        (
            "static_min_image_diff",
            1.5,
            r"static_min_image_diff=1.5: expected a mean grey-level difference in \[0, 1\)",
        ),
        ("video_crop_bottom", 1.0, r"video_crop_bottom=1.0: expected a fraction in \[0, 1\)"),
    ],
)
def test_config_refuses_bad_video_fields_naming_what_it_received(field, value, message):
    with pytest.raises(ValueError, match=message):
        DataConfig(**{field: value})
    with pytest.raises(
        ValueError, match="target_fps=10.0 and frame_stride=3: expected one of the two"
    ):
        DataConfig(target_fps=10.0, frame_stride=3)


@pytest.mark.slow  # imports TensorFlow
def test_inspect_report_shows_pairs_exclusions_warnings_and_resized_K(tmp_path):
    from data_pipeline import inspect_cli

    clip = _write_clip(tmp_path / "stop.avi", _frames([0, 0, 6, 12, 18, 24, 30, 36, 42, 48]))
    fx.truncate(clip)
    decoded = len(_decode_all(clip))
    config = _config(tmp_path, data_dir=clip, height=32, width=64, video_crop_bottom=0.25)
    report = json.loads(json.dumps(inspect_cli.build_report(config)))
    assert report["pairs"] == decoded - 2 and report["excluded"] == {
        "static pairs (mean |I_t - I_t+1| < 0.01, grey in [0, 1] at 64x36)": 1
    }
    assert (
        len(report["warnings"]) == 1
        and f"reports 10 frames (CAP_PROP_FRAME_COUNT) but {decoded}" in report["warnings"][0]
    )
    assert report["crop_bottom"] == {"fraction": 0.25, "rows_kept": 48}
    sx, sy = 64 / 128, 32 / 48
    np.testing.assert_allclose(
        report["K"]["resized"],
        [[64 * sx, 0, (63.5 + 0.5) * sx - 0.5], [0, 64 * sy, (31.5 + 0.5) * sy - 0.5], [0, 0, 1]],
        rtol=1e-6,
    )


@pytest.mark.slow  # imports TensorFlow
def test_pipeline_resizes_the_frames_and_scales_K(tmp_path):
    from data_pipeline import build_dataset

    clip = _clip(tmp_path, count=3)
    config = _config(tmp_path, data_dir=clip, height=32, width=64, augment=False, shuffle=False)
    dataset, pairs = build_dataset(config, batch_size=2)
    batch = next(iter(dataset))
    assert pairs == 2 and batch["image"].shape == (2, 32, 64, 2)
    np.testing.assert_allclose(
        batch["K"].numpy()[0], [[32, 0, 31.5], [0, 32, 15.5], [0, 0, 1]], rtol=1e-6
    )
    import tensorflow as tf

    # The first frame OpenCV decodes from the clip, resized as augment.resize does: the cache
    # changed no pixel.
    source = tf.image.convert_image_dtype(_decode_all(clip)[0][..., ::-1], tf.float32)
    expected = tf.round(
        tf.clip_by_value(tf.image.resize(source, (32, 64), antialias=True), 0.0, 1.0) * 255.0
    )
    np.testing.assert_array_equal(
        np.round(batch["rgb"].numpy()[0, ..., :3] * 255.0), expected.numpy()
    )


@pytest.mark.slow  # imports TensorFlow
def test_video_joins_a_mix_and_stages_with_its_own_K(tmp_path):
    from data_pipeline import plan_stages

    clip = _clip(tmp_path, count=4)
    kitti = str(tmp_path / "kitti")
    fx.make_kitti_raw(kitti, drives=(("2011_09_26", "0001", 3),))
    dirs = f"video={clip},kitti_raw={kitti}"
    mix = plan_stages(
        _config(tmp_path, dataset="video:0.5,kitti_raw:0.5", data_dirs=dirs, height=32, width=64)
    )
    assert [(n, len(s.records)) for n, _, s in mix[0].sources] == [("video", 3), ("kitti_raw", 2)]
    staged = plan_stages(
        _config(tmp_path, stages="video@1;kitti_raw@1", data_dirs=dirs, height=32, width=64)
    )
    assert [p.pairs_per_epoch for p in staged] == [3, 2]
    np.testing.assert_allclose(staged[0].sources[0][2].records[0].K_matrix(), FOV90_K)
    np.testing.assert_allclose(staged[1].sources[0][2].records[0].K_matrix(), fx.KITTI_K, rtol=1e-6)


@pytest.mark.slow  # imports TensorFlow (through the training config)
def test_own_video_flagfile_names_real_fields_and_valid_values():
    from dfpnet_tf.training import config as train_config

    path = os.path.join(os.path.dirname(__file__), os.pardir, "experiments", "own_video.cfg")
    with open(path, encoding="utf-8") as f:
        lines = [line.strip() for line in f if line.strip() and not line.startswith("#")]
    data = [line[len("--data=") :] for line in lines if line.startswith("--data=")]
    train = [line[len("--train=") :] for line in lines if line.startswith("--train=")]
    assert len(data) + len(train) + 1 == len(lines)  # and --model_preset
    config = train_config.apply_overrides(DataConfig(), data, "data")
    assert (config.dataset, config.fov_deg, config.frame_stride, config.height, config.width) == (
        "video",
        100.0,
        3,
        256,
        448,
    )
    assert train_config.apply_overrides(train_config.TrainConfig(), train, "train").init_from
