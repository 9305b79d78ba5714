"""CNN runtimes (OpenVINO, ONNX Runtime) against torch eager, the export cache, device
resolution and the process thread budget."""

from __future__ import annotations

import json
import logging
import os

import cv2
import numpy as np
import pytest
import torch
from conftest import shared_path
from pydantic import ValidationError

from loopclosure.features import FeatureConfig, build_extractor, export_cache, runtime
from loopclosure.features.extractor import resize
from loopclosure.types import LocalFeatures

torch.set_num_threads(1)
FAST = ("openvino", "onnxruntime")
RTOL = 1e-4  # the contract: equal to torch's outputs within 1e-4 relative (float32)


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cnn_cache")


@pytest.fixture(scope="module")
def reference():
    return build_extractor(FeatureConfig(runtime="torch", device="cpu"))


@pytest.fixture(scope="module")
def reference_outputs(reference):
    """torch's outputs per (image, scale, pass), computed once for every runtime compared."""
    memo: dict = {}

    def run(key, pas, image):
        if (key, pas) not in memo:
            memo[key, pas] = (reference.runner.run(pas, image) if pas in ("global", "local")
                              else getattr(reference, pas)(image))
        return memo[key, pas]

    return run


@pytest.fixture(scope="module")
def fast(cache_dir):
    return {rt: build_extractor(FeatureConfig(runtime=rt, cache_dir=cache_dir)) for rt in FAST}


@pytest.fixture(scope="module")
def images():
    """Real and synthetic frames of different sizes (odd and even, after each scale)."""
    def grey(*parts):
        img = cv2.imread(str(shared_path(*parts)), cv2.IMREAD_GRAYSCALE)
        assert img is not None
        return img

    from slam.datasets.synthetic import make_sequence

    return {
        "kitti06_1226x370": grey("kitti_stereo_snippets", "seq1", "image_l", "000000.png"),
        "kitti01_1241x376": grey("kitti_stereo_snippets", "seq2", "image_l", "000025.png"),
        "synthetic_640x192": make_sequence(n_frames=20, seed=0, lidar=False)[5].left,
        "vpr_corridor_160x120": grey("vpr_corridor", "query", "0000000.jpg"),
        "euroc_752x480": grey("euroc_loop_pairs", "left_img_0.png"),
    }


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    assert a.shape == b.shape
    return float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-12))


def assert_local_equal(ref: LocalFeatures, got: LocalFeatures) -> None:
    """Same keypoints, scores and descriptors within RTOL. A keypoint may be kept by one and
    not the other only when its score ties the selection cut-off within RTOL (the last of the
    max_features kept); scores that tie within RTOL may also swap order."""
    a = {tuple(k): i for i, k in enumerate(ref.keypoints)}
    b = {tuple(k): i for i, k in enumerate(got.keypoints)}
    common = sorted(set(a) & set(b))
    ia, ib = [a[k] for k in common], [b[k] for k in common]
    top = float(ref.scores.max())
    assert np.abs(ref.scores[ia] - got.scores[ib]).max() <= RTOL * top
    assert np.abs(ref.descriptors[ia] - got.descriptors[ib]).max() <= RTOL
    for feats, only in ((ref, set(a) - set(b)), (got, set(b) - set(a))):
        idx = {tuple(k): i for i, k in enumerate(feats.keypoints)}
        for k in only:
            assert feats.scores[idx[k]] - feats.scores.min() <= RTOL * top, k
    assert len(common) >= 0.98 * len(ref)


@pytest.mark.slow
@pytest.mark.parametrize("rt", FAST)
def test_fast_runtime_equals_torch(rt, fast, reference, reference_outputs, images):
    ext = fast[rt]
    assert ext.describe()["runtime"] == rt and ext.describe()["device"] == "cpu"
    shapes = set()
    for name, img in images.items():
        for scale in (0.5, 1.4, 2.0):
            small = resize(img, scale)
            shapes.add(small.shape)
            for pas in ("global", "local"):  # pooled; features and scores
                for want, got in zip(reference_outputs((name, scale), pas, small),
                                     ext.runner.run(pas, small), strict=True):
                    assert rel_err(want, got) <= RTOL, (name, scale, pas)
        g_ref, g = reference_outputs(name, "extract_global", img), ext.extract_global(img)
        assert np.abs(g_ref - g).max() <= RTOL, name  # unit vectors: absolute = relative
        assert_local_equal(reference_outputs(name, "extract_local", img), ext.extract_local(img))
    assert len(shapes) == 15 and any(h % 2 for h, _ in shapes) and any(w % 2 for _, w in shapes)
    img = images["kitti06_1226x370"]  # deterministic
    a, b = ext.extract_local(img), ext.extract_local(img)
    assert np.array_equal(a.keypoints, b.keypoints) and np.array_equal(a.descriptors,
                                                                         b.descriptors)


@pytest.mark.parametrize("rt", FAST)
def test_resnet50_exports_too(rt, cache_dir, images):
    """The other backbone (random weights: only the equality matters) on one small image."""
    torch.manual_seed(0)
    cfg = {"backbone": "resnet50", "allow_random_weights": True}
    ref = build_extractor(FeatureConfig(runtime="torch", device="cpu", **cfg))
    ext = build_extractor(FeatureConfig(runtime=rt, cache_dir=cache_dir, **cfg))
    ext.backbone.module.load_state_dict(ref.backbone.module.state_dict())
    img = images["vpr_corridor_160x120"]
    for pas in ("global", "local"):
        small = resize(img, 1.4)
        for want, got in zip(ref.runner.run(pas, small), ext.runner.run(pas, small),
                             strict=True):
            assert rel_err(want, got) <= RTOL, pas
    assert ext.describe()["runtime"] == rt and ext.global_dim == 1024


def _entry_stats(ext) -> dict:
    return {(tap, p.name): (p.stat().st_ino, p.stat().st_mtime_ns)
            for tap, folder in ext.runner.entries.items() for p in folder.iterdir()}


@pytest.mark.slow
def test_cache_is_reused_and_a_broken_entry_rebuilt(tmp_path, reference, images, caplog):
    img = images["synthetic_640x192"]
    cfg = FeatureConfig(runtime="openvino", cache_dir=tmp_path)
    start = export_cache.EXPORT_COUNT["openvino"]
    first = build_extractor(cfg)
    first.extract(img)
    assert export_cache.EXPORT_COUNT["openvino"] == start + 2  # global + local pass
    stats = _entry_stats(first)
    assert {name for _, name in stats} == {"model.xml", "model.bin", "manifest.json"}
    assert os.environ.get("OPENVINO_TELEMETRY_OPTOUT") == "1"  # set before openvino's import

    second = build_extractor(cfg)
    g, _ = second.extract(img)
    assert export_cache.EXPORT_COUNT["openvino"] == start + 2  # no re-export
    assert _entry_stats(second) == stats  # the same files, untouched
    assert np.abs(g - reference.extract_global(img)).max() <= RTOL

    local_bin = second.runner.entries["local"] / "model.bin"
    data = local_bin.read_bytes()
    local_bin.write_bytes(data[: len(data) // 2])  # truncated
    caplog.set_level(logging.WARNING, logger="loopclosure.features.export_cache")
    third = build_extractor(cfg)
    loc3 = third.extract_local(img)
    assert export_cache.EXPORT_COUNT["openvino"] == start + 3
    assert str(local_bin) in caplog.text and "truncated" in caplog.text
    assert_local_equal(reference.extract_local(img), loc3)
    assert local_bin.stat().st_size == len(data)

    # Same size, one byte changed: the hash catches it.
    flipped = bytearray(data)
    flipped[len(flipped) // 2] ^= 0xFF
    local_bin.write_bytes(bytes(flipped))
    caplog.clear()
    build_extractor(cfg).extract_local(img)
    assert export_cache.EXPORT_COUNT["openvino"] == start + 4
    assert "SHA-256 differs" in caplog.text and str(local_bin) in caplog.text

    # A foreign entry (other weights) in the expected folder is not used.
    manifest = second.runner.entries["global"] / export_cache.MANIFEST
    meta = json.loads(manifest.read_text())
    meta["key"]["weights_sha256"] = "0" * 64
    manifest.write_text(json.dumps(meta))
    caplog.clear()
    build_extractor(cfg).extract_global(img)
    assert export_cache.EXPORT_COUNT["openvino"] == start + 5
    assert "foreign entry" in caplog.text
    assert not [p for p in tmp_path.iterdir() if p.name.startswith((".tmp", ".stale"))]


def test_cache_dir_from_environment_and_unwritable(tmp_path, monkeypatch, images):
    monkeypatch.setenv(export_cache.CACHE_ENV, str(tmp_path / "env_cache"))
    assert export_cache.default_cache_dir() == tmp_path / "env_cache"
    ext = build_extractor(FeatureConfig(runtime="onnxruntime"))
    ext.extract_global(images["vpr_corridor_160x120"])
    assert ext.runner.entries["global"].parent == tmp_path / "env_cache"
    (tmp_path / "a_file").write_text("not a folder")
    bad = build_extractor(FeatureConfig(runtime="onnxruntime", cache_dir=tmp_path / "a_file"))
    with pytest.raises(ValueError, match=r"cache_dir .*a_file.*cannot create"):
        bad.extract_global(images["vpr_corridor_160x120"])


def test_unavailable_runtime_is_a_clear_error(monkeypatch, caplog):
    real = runtime.available
    monkeypatch.setattr(runtime, "available", lambda name: name != "openvino" and real(name))
    with pytest.raises(ImportError, match=r"runtime 'openvino' needs the Python package "
                                          r"'openvino'.*pip install openvino"):
        build_extractor(FeatureConfig(runtime="openvino"))
    assert runtime.resolve_runtime("auto", "cpu") == "onnxruntime"
    monkeypatch.setattr(runtime, "available", lambda name: name == "torch")
    with caplog.at_level(logging.WARNING, logger="loopclosure.features.runtime"):
        assert runtime.resolve_runtime("auto", "cpu") == "torch"
    assert "neither openvino nor onnxruntime" in caplog.text
    with pytest.raises(ValueError, match="runtime must be"):
        runtime.resolve_runtime("tensorrt", "cpu")


def test_device_resolution_and_cpu_only_runtimes():
    with pytest.raises(ValueError, match="runs on the CPU only.*'cuda'"):
        runtime.resolve_runtime("openvino", "cuda")
    assert runtime.resolve_runtime("auto", "cuda:0") == "torch"
    with pytest.raises(ValidationError, match="device must be"):
        FeatureConfig(device="tpu")
    with pytest.raises(ValidationError, match="runtime"):
        FeatureConfig(runtime="tensorrt")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_auto_is_cpu_and_cuda_is_an_error_without_cuda():
    assert runtime.resolve_device("auto") == "cpu"
    assert FeatureConfig().device == "auto" and FeatureConfig().runtime == "auto"
    ext = build_extractor(FeatureConfig(local_method="sift"))
    assert ext.describe()["device"] == "cpu" and ext.describe()["runtime"] == "openvino"
    for device in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=rf"device '{device}': torch sees no CUDA device"):
            build_extractor(FeatureConfig(device=device))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU (none here)")
def test_cuda_device_equals_cpu(reference, images):
    ext = build_extractor(FeatureConfig())  # auto -> cuda, runtime torch
    assert ext.describe()["device"] == "cuda" and ext.describe()["runtime"] == "torch"
    assert next(ext.backbone.module.parameters()).is_cuda
    for name in ("kitti06_1226x370", "euroc_752x480"):
        img = images[name]
        assert np.abs(ext.extract_global(img) - reference.extract_global(img)).max() <= RTOL
        assert_local_equal(reference.extract_local(img), ext.extract_local(img))
    with pytest.raises(ValueError, match="no such CUDA device"):
        runtime.resolve_device(f"cuda:{torch.cuda.device_count()}")


# ------------------------------------------------------------------ thread budget
def test_thread_budget_sets_every_library(tmp_path, images):
    from threadpoolctl import threadpool_info

    from slam.threads import apply_thread_budget

    before = (torch.get_num_threads(), cv2.getNumThreads())
    try:
        got = apply_thread_budget(1)
        assert got["threads"] == 1 and torch.get_num_threads() == 1
        assert cv2.getNumThreads() == 1 and runtime.cnn_threads() == 1
        blas = [p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"]
        assert blas and set(blas) == {1} and got["blas"] == [1]
        ext = build_extractor(FeatureConfig(runtime="openvino", cache_dir=tmp_path))
        img = images["vpr_corridor_160x120"]
        ext.extract_global(img)
        compiled = ext.runner.compiled("global", (1, 3, *resize(img, 0.5).shape))
        assert len(ext.runner._compiled) == 1  # the one extract_global compiled
        assert int(compiled.get_property("INFERENCE_NUM_THREADS")) == 1
        assert str(compiled.get_property("INFERENCE_PRECISION_HINT")) in ("<Type: 'float32'>",
                                                                          "f32")
        apply_thread_budget(2)
        assert torch.get_num_threads() == 2 and cv2.getNumThreads() == 2
        ort = build_extractor(FeatureConfig(runtime="onnxruntime", cache_dir=tmp_path))
        ort.extract_global(img)
        assert ort.runner.model("global").get_session_options().intra_op_num_threads == 2
        for bad in (0, -1, 1.5, "2", True):
            with pytest.raises(ValueError, match="threads must be a positive integer"):
                apply_thread_budget(bad)
    finally:
        apply_thread_budget(before[0])
        cv2.setNumThreads(before[1])
        runtime.set_cnn_threads(None)


def test_threads_setting_in_the_run_config():
    from slam.config import SlamConfig

    assert SlamConfig().run.threads is None and SlamConfig().run.cnn_threads is None
    assert SlamConfig.model_validate({"run": {"threads": 1}}).run.threads == 1
    assert SlamConfig.model_validate({"run": {"cnn_threads": 2}}).run.cnn_threads == 2
    for key in ("threads", "cnn_threads"):
        with pytest.raises(ValidationError, match=key):
            SlamConfig.model_validate({"run": {key: 0}})


def test_the_cnn_runtime_gets_its_own_thread_count(tmp_path, images):
    """The pipeline's default: every library one thread per overlapped stage, the fast CNN all
    cores; an explicit `threads` holds for the CNN too unless `cnn_threads` is given."""
    from slam.threads import apply_thread_budget, available_cores, pipeline_cnn_threads

    assert pipeline_cnn_threads(None, None) == available_cores()
    assert pipeline_cnn_threads(None, 1) == 1 and pipeline_cnn_threads(3, 1) == 3
    with pytest.raises(ValueError, match="threads must be a positive integer"):
        pipeline_cnn_threads(0, None)
    before = torch.get_num_threads()
    try:
        got = apply_thread_budget(1, cnn_threads=2)
        assert got["threads"] == 1 and got["cnn_runtime"] == 2
        assert torch.get_num_threads() == 1 and cv2.getNumThreads() == 1
        assert runtime.cnn_threads() == 2
        ext = build_extractor(FeatureConfig(runtime="openvino", cache_dir=tmp_path))
        img = images["vpr_corridor_160x120"]
        ext.extract_global(img)
        compiled = ext.runner.compiled("global", (1, 3, *resize(img, 0.5).shape))
        assert ext.runner.threads == 2  # OpenVINO clamps to the cores this process may use
        assert int(compiled.get_property("INFERENCE_NUM_THREADS")) == min(2, available_cores())
    finally:
        apply_thread_budget(before)
        runtime.set_cnn_threads(None)


def test_bf16_precision_is_openvino_only():
    with pytest.raises(ValidationError, match="OpenVINO only"):
        FeatureConfig(precision="bf16", runtime="torch")
    with pytest.raises(ValidationError, match="OpenVINO only"):
        FeatureConfig(precision="bf16", runtime="onnxruntime")
    with pytest.raises(ValueError, match="OpenVINO only"):
        runtime.make_runner({}, None, "torch", "cpu", None, 1, "bf16")
    assert FeatureConfig().precision == "f32"


def test_bf16_precision_changes_outputs_a_little_and_keeps_the_loop_decisions(
        cache_dir, images, caplog):
    """bf16 (benchmarks/precision.py measures its accuracy): where the CPU has native bf16 the
    outputs move (global descriptors stay within cosine 0.999 of f32's) and the EuRoC loop
    pair img_2/img_3 stays above tau while the non-loop img_0/img_2 stays at 0; elsewhere
    OpenVINO runs f32, says so, and the outputs equal f32's."""

    f32 = build_extractor(FeatureConfig(runtime="openvino", cache_dir=cache_dir))
    with caplog.at_level(logging.WARNING, logger="loopclosure.features.runtime"):
        bf16 = build_extractor(FeatureConfig(precision="bf16", cache_dir=cache_dir))
        g16 = bf16.extract_global(images["kitti06_1226x370"])
    g32 = f32.extract_global(images["kitti06_1226x370"])
    assert bf16.runner.compiled_precision in ("bf16", "f32")
    if bf16.runner.compiled_precision == "f32":
        assert "no native bf16" in caplog.text
        assert rel_err(g32, g16) <= RTOL
        return
    cos = float(g32 @ g16 / (np.linalg.norm(g32) * np.linalg.norm(g16)))
    assert 0.999 < cos < 1.0 - 1e-7  # changed, a little
    assert_euroc_loop_decisions(bf16)


def assert_euroc_loop_decisions(extractor) -> None:
    """The EuRoC loop pair img_2/img_3 clears tau = 30; the non-loop img_0/img_2 has < 8."""
    from loopclosure.config import DetectorConfig
    from loopclosure.verification import verify

    cfg = DetectorConfig()
    grey = {k: cv2.imread(str(shared_path("euroc_loop_pairs", f"left_img_{k}.png")),
                          cv2.IMREAD_GRAYSCALE) for k in (0, 2, 3)}
    feats = {k: extractor.extract_local(img) for k, img in grey.items()}
    assert verify(feats[3], feats[2], cfg.matching, cfg.ransac, cfg.seed).n_inliers >= 30
    assert verify(feats[2], feats[0], cfg.matching, cfg.ransac, cfg.seed).n_inliers < 8


def test_int8_precision_rules_and_a_missing_nncf(monkeypatch):
    with pytest.raises(ValidationError, match="OpenVINO only"):
        FeatureConfig(precision="int8", runtime="torch")
    with pytest.raises(ValidationError, match="local pass"):
        FeatureConfig(precision="int8", local_method="sift")
    monkeypatch.setitem(__import__("sys").modules, "nncf", None)  # as if not installed
    with pytest.raises(ValueError, match="pip install nncf"):
        runtime._import_nncf()


def test_int8_calibration_images_are_generated_the_same_everywhere():
    from loopclosure.features.calibration import calibration_image, calibration_images

    a, b = calibration_images(3), calibration_images(3)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert a[0].shape == (192, 640) and a[0].dtype == np.uint8
    assert not np.array_equal(calibration_image(0), calibration_image(1))
    assert 20 < a[0].std() < 90  # textured, not flat or saturated


@pytest.mark.slow
def test_int8_local_pass_is_cached_deterministic_and_keeps_the_loop_decisions(tmp_path, images):
    """precision int8 (benchmarks/precision.py measures its accuracy): the local pass is
    quantised once per cache (the same model files from two fresh caches: deterministic), the
    global pass stays f32 exactly, and the EuRoC loop pair img_2/img_3 stays above tau while
    the non-loop img_0/img_2 stays under 8 inliers."""
    pytest.importorskip("nncf")

    def build(cache):
        return build_extractor(FeatureConfig(precision="int8", cache_dir=cache))

    f32 = build_extractor(FeatureConfig(runtime="openvino", cache_dir=tmp_path / "a"))
    int8 = build(tmp_path / "a")
    img = images["kitti06_1226x370"]
    assert np.array_equal(int8.extract_global(img), f32.extract_global(img))
    local8 = int8.extract_local(img)
    assert int8.runner.compiled_precision == "int8"
    count = export_cache.EXPORT_COUNT["openvino"]
    again = build(tmp_path / "a")
    assert np.array_equal(again.extract_local(img).descriptors, local8.descriptors)
    assert export_cache.EXPORT_COUNT["openvino"] == count  # read from the cache
    fresh = build(tmp_path / "b")
    fresh.extract_local(img)
    files = [(e.runner.entries["local-int8"] / "model.bin").read_bytes() for e in (int8, fresh)]
    assert files[0] == files[1]
    assert_euroc_loop_decisions(int8)
    # another local scale is calibrated on other inputs: its own cache entry, not this one
    nncf = pytest.importorskip("nncf")
    other = build_extractor(FeatureConfig(precision="int8", cache_dir=tmp_path / "a",
                                          local_scale=2.0))
    assert other.runner.int8_key("local", nncf) != int8.runner.int8_key("local", nncf)
    assert again.runner.int8_key("local", nncf) == int8.runner.int8_key("local", nncf)


def test_an_edit_of_the_network_code_is_not_served_an_old_export(tmp_path, images,
                                                                 monkeypatch):
    """The cache key holds a digest of the modules that define the exported graphs: code
    that changed since an export gets a new one (a stale graph would disagree with torch)."""
    cfg = FeatureConfig(runtime="openvino", cache_dir=tmp_path)
    first = build_extractor(cfg)
    first.extract_global(images["kitti06_1226x370"])
    count = export_cache.EXPORT_COUNT["openvino"]
    assert export_cache.code_digest() in json.dumps(first.runner.key("global"))
    monkeypatch.setattr(export_cache, "code_digest", lambda: "0" * 64)  # as after an edit
    edited = build_extractor(cfg)
    edited.extract_global(images["kitti06_1226x370"])
    assert export_cache.EXPORT_COUNT["openvino"] == count + 1
    assert edited.runner.entries["global"] != first.runner.entries["global"]
