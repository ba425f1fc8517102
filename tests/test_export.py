"""Tests of dfpnet_tf.export.savedmodel: the serving graph, the per-task signatures and the
SavedModel."""

import json
import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest
import tensorflow as tf

from dfpnet_tf.export import savedmodel
from dfpnet_tf.model import DFPNetConfig

ENV = {**os.environ, "TF_CPP_MIN_LOG_LEVEL": "2"}


def _frames(batch, height, width, seed=0):
    rng = np.random.default_rng(seed)
    image_t = rng.integers(0, 256, (batch, height, width, 3), dtype=np.uint8)
    image_t1 = np.roll(image_t, 2, axis=2)
    return image_t, image_t1


# --- pure pre/post-processing (no model) ---------------------------------------------------------------


@pytest.mark.parametrize(
    "size, expected",
    [
        ((192, 608), (192, 608)),
        ((70, 100), (64, 96)),
        ((80, 112), (96, 128)),
        ((375, 1242), (384, 1248)),
        ((5, 15), (32, 32)),
        ((48, 47), (64, 32)),
    ],
)
def test_network_size_rounds_to_nearest_multiple_of_32(size, expected):
    assert savedmodel.network_size(*size) == expected
    as_tensors = savedmodel.network_size(tf.constant(size[0]), tf.constant(size[1]))
    assert tuple(int(v) for v in as_tensors) == expected


def test_preprocess_gray_matches_opencv_and_resizes():
    image_t, image_t1 = _frames(2, 64, 96)
    pair, input_size, net_size = savedmodel.preprocess(image_t, image_t1)
    assert input_size == net_size == (64, 96)
    assert pair.shape == (2, 64, 96, 2) and pair.dtype == tf.float32
    # OpenCV's RGB2GRAY uses the same ITU-R 601 weights; it rounds to uint8, hence the 1/255
    # tolerance.
    for b in range(2):
        for c, image in enumerate((image_t, image_t1)):
            expected = cv2.cvtColor(image[b], cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            np.testing.assert_allclose(pair[b, ..., c].numpy(), expected, atol=0.6 / 255.0)
    pair, input_size, net_size = savedmodel.preprocess(*_frames(1, 70, 100))
    assert input_size == (70, 100) and net_size == (64, 96) and pair.shape == (1, 64, 96, 2)


def test_postprocess_rescales_flow_per_axis_and_keeps_pose():
    flow = np.zeros((1, 64, 96, 2), np.float32)
    flow[..., 0], flow[..., 1] = 3.0, -2.0
    outputs = {
        "flow": flow,
        "depth": np.full((1, 64, 96, 1), 7.0, np.float32),
        "occlusion": np.full((1, 64, 96, 1), 0.25, np.float32),
        "pose": np.arange(6, dtype=np.float32)[None],
    }
    result = savedmodel.postprocess(outputs, (70, 100), (64, 96))
    assert result["flow"].shape == (1, 70, 100, 2)
    np.testing.assert_allclose(result["flow"][..., 0], 3.0 * 100 / 96, rtol=1e-6)
    np.testing.assert_allclose(result["flow"][..., 1], -2.0 * 70 / 64, rtol=1e-6)
    np.testing.assert_allclose(result["depth"], 7.0, rtol=1e-6)  # depth is not a length in pixels
    np.testing.assert_allclose(result["occlusion"], 0.25, rtol=1e-6)
    np.testing.assert_array_equal(result["pose"], outputs["pose"])


def test_preprocess_rejects_bad_frames():
    image_t, image_t1 = _frames(1, 64, 96)
    with pytest.raises(ValueError, match="same shape"):
        savedmodel.preprocess(image_t, image_t1[:, :32])
    with pytest.raises(ValueError, match="uint8"):
        savedmodel.preprocess(image_t.astype(np.float32), image_t1)
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        savedmodel.preprocess(image_t[..., :2], image_t1[..., :2])


def test_load_serving_model_reports_missing_and_corrupt_dirs(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        savedmodel.load_serving_model(str(tmp_path / "nothing"))
    with pytest.raises(FileNotFoundError, match="no saved_model.pb"):
        savedmodel.load_serving_model(str(tmp_path))
    (tmp_path / "saved_model.pb").write_bytes(b"this is not a protobuf")
    with pytest.raises(ValueError, match="not a loadable SavedModel"):
        savedmodel.load_serving_model(str(tmp_path))


# --- with a tiny model -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def serving(tiny_model):
    return savedmodel.DFPNetServing(tiny_model)  # conftest's, seed 0


@pytest.mark.slow
def test_serving_matches_keras_at_a_multiple_of_32(serving):
    image_t, image_t1 = _frames(2, 64, 96)
    pair, _, _ = savedmodel.preprocess(image_t, image_t1)
    keras = serving.model(pair, training=False)
    for signature in serving.signatures:
        result = serving.serve(signature, image_t, image_t1)
        expected_keys = {
            k for h in savedmodel.signature_heads(signature) for k in savedmodel.HEAD_OUTPUTS[h]
        }
        assert set(result) == expected_keys
        for key, value in result.items():
            np.testing.assert_allclose(value.numpy(), keras[key].numpy(), rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_serving_at_other_sizes_runs_the_net_at_the_nearest_multiple(serving):
    image_t, image_t1 = _frames(1, 70, 100)
    result = serving.serve("serving_default", image_t, image_t1)
    assert result["depth"].shape == (1, 70, 100, 1) and result["flow"].shape == (1, 70, 100, 2)
    assert result["occlusion"].shape == (1, 70, 100, 1) and result["pose"].shape == (1, 6)
    pair = tf.image.resize(savedmodel.preprocess(image_t, image_t1)[0], (64, 96))
    keras = serving.model(pair, training=False)
    flow = tf.image.resize(keras["flow"], (70, 100)).numpy() * np.array(
        [100 / 96, 70 / 64], np.float32
    )
    np.testing.assert_allclose(result["flow"].numpy(), flow, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(result["pose"].numpy(), keras["pose"].numpy(), rtol=1e-5, atol=1e-7)


@pytest.mark.slow
@pytest.mark.parametrize(
    "signature, parts",
    [
        ("depth", ("encoder", "depth_head")),
        ("flow", ("encoder", "flow_head")),
        ("pose", ("encoder", "pose_head")),
    ],
)
def test_task_signature_contains_only_its_head(serving, signature, parts):
    function = serving.function(signature).get_concrete_function()
    layers = {layer.name: layer for layer in serving.model.layers}
    expected = {id(v) for part in parts for v in layers[part].variables}
    assert {id(v) for v in function.variables} == expected
    others = {"depth_head", "flow_head", "pose_head"} - set(parts)
    names = [op.name for op in function.graph.get_operations()]
    assert not [n for n in names if any(f"/{other}/" in n for other in others)]
    assert [
        n for n in names if f"/{parts[1]}/" in n
    ]  # the positive control: the scope names are as assumed


@pytest.mark.slow
def test_mismatched_frames_fail_at_run_time_in_the_dynamic_signature(serving):
    function = serving.function("pose")
    image_t, _ = _frames(1, 64, 96)
    with pytest.raises(tf.errors.InvalidArgumentError, match="same shape"):
        function(tf.constant(image_t), tf.constant(_frames(1, 64, 128)[0]))


FRESH_PROCESS = textwrap.dedent(
    """
    import json, sys
    import numpy as np
    import tensorflow as tf
    model_dir, inputs, outputs = sys.argv[1:4]
    frames = np.load(inputs)
    loaded = tf.saved_model.load(model_dir)
    results = {}
    for name, function in loaded.signatures.items():
        out = function(image_t=tf.constant(frames["image_t"]), image_t1=tf.constant(frames["image_t1"]))
        results.update({f"{name}/{k}": v.numpy() for k, v in out.items()})
    np.savez(outputs, **results)
    project = sorted(m for m in sys.modules if m.split(".")[0] in ("dfpnet_tf", "data_pipeline", "tensorflow_addons"))
    print(json.dumps({"signatures": sorted(loaded.signatures), "project_modules": project}))
    """
)


@pytest.mark.slow
def test_saved_model_loads_and_agrees_in_a_fresh_process(serving, tmp_path):
    model_dir = str(tmp_path / "export")
    savedmodel.export_saved_model(serving.model, DFPNetConfig.tiny(), model_dir)
    metadata = json.loads((tmp_path / "export" / savedmodel.METADATA_FILE).read_text())
    assert metadata["model_config"] == DFPNetConfig.tiny().to_dict()
    image_t, image_t1 = _frames(2, 70, 100, seed=3)
    np.savez(tmp_path / "frames.npz", image_t=image_t, image_t1=image_t1)
    script = tmp_path / "fresh.py"
    script.write_text(FRESH_PROCESS)
    # cwd outside the repository, so the project cannot be imported by accident from the working
    # dir.
    done = subprocess.run(
        [
            sys.executable,
            str(script),
            model_dir,
            str(tmp_path / "frames.npz"),
            str(tmp_path / "out.npz"),
        ],
        capture_output=True,
        text=True,
        env=ENV,
        cwd=str(tmp_path),
        timeout=300,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    report = json.loads(done.stdout.strip().splitlines()[-1])
    assert report["signatures"] == sorted(savedmodel.SIGNATURES)
    assert report["project_modules"] == []
    fresh = np.load(tmp_path / "out.npz")
    # Keras (eager) against the SavedModel graph: same kernels, so only float32 rounding differs.
    for signature in savedmodel.SIGNATURES:
        eager = serving.serve(signature, image_t, image_t1)
        for key, value in eager.items():
            np.testing.assert_allclose(
                fresh[f"{signature}/{key}"], value.numpy(), rtol=1e-4, atol=1e-5
            )
