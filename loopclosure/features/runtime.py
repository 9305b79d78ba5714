"""Where and how the CNN runs: device resolution (`auto` -> CUDA when torch sees it), the
inference runtime (torch eager, OpenVINO, ONNX Runtime) and the CNN's thread count.

The fast runtimes run a graph exported from the very modules torch runs (same weights, same
BatchNorm folding): the global pass (backbone tap + pooling) and the local pass (backbone tap
+ attention scores), each traced once with symbolic SAME padding, so one graph serves every
input size (OpenVINO then compiles a static-shape copy per input size, kept in a small LRU;
ONNX Runtime runs the dynamic graph). Exports are cached on disk (export_cache.py). Both run in
float32 by default: OpenVINO's `INFERENCE_PRECISION_HINT` is set to f32 (its default on CPUs
with AMX/AVX512-BF16 is bf16, which changes the outputs) and checked after compiling.
`FeatureConfig.precision = "bf16"` asks OpenVINO for bf16 instead (about twice as fast where
the CPU has it); "int8" quantises the local pass with NNCF on the generated calibration images
of calibration.py, cached like an export (its key adds the calibration and NNCF's version).
Their accuracy is measured in docs/RESULTS.md, 'Reduced precision'.

Threads: `set_cnn_threads(n)` sets the process-wide default for OpenVINO's
INFERENCE_NUM_THREADS and ONNX Runtime's intra-op threads (slam/threads.py calls it together
with torch, OpenCV and BLAS); `FeatureConfig.num_threads` overrides it for one extractor.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib
import importlib.util
import io
import logging
import os
import warnings
from collections import OrderedDict
from pathlib import Path

import numpy as np
import torch
from torch import nn

from loopclosure.features import export_cache
from loopclosure.features.calibration import CALIBRATION_VERSION

log = logging.getLogger(__name__)

RUNTIMES = ("torch", "openvino", "onnxruntime")
CPU_ONLY = ("openvino", "onnxruntime")
EXAMPLE_SHAPE = (1, 3, 96, 128)  # trace input; the exported graph is size-independent
MAX_COMPILED_SHAPES = 8  # OpenVINO static-shape models kept (pass, input size)
_CNN_THREADS: int | None = None


def set_cnn_threads(n: int | None) -> None:
    """Process-wide default thread count of the fast runtimes (None: torch's count)."""
    global _CNN_THREADS
    if n is not None and (not isinstance(n, int) or n < 1):
        raise ValueError(f"CNN threads must be a positive int or None, got {n!r}")
    _CNN_THREADS = n


def cnn_threads(requested: int | None = None) -> int:
    """Threads for one CNN: `requested`, else the process default, else torch's count."""
    return int(requested or _CNN_THREADS or torch.get_num_threads())


def resolve_device(device: str) -> str:
    """'auto' -> 'cuda' when torch sees a CUDA device, else 'cpu'; 'cuda[:N]' is checked."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cpu":
        return device
    if not device.startswith("cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {device!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"device {device!r}: torch sees no CUDA device "
                         f"(torch {torch.__version__}, torch.cuda.is_available() is False); "
                         "use device 'cpu' or 'auto'")
    index = device.partition(":")[2]
    if index and (not index.isdigit() or int(index) >= torch.cuda.device_count()):
        raise ValueError(f"device {device!r}: no such CUDA device "
                         f"({torch.cuda.device_count()} visible)")
    return device


def float32_mode(device: str):
    """A context where CUDA convolutions run in full float32 (cuDNN's default allows TF32,
    about 1e-3 relative error per layer); a no-op on the CPU."""
    if not str(device).startswith("cuda"):
        return contextlib.nullcontext()
    cudnn = torch.backends.cudnn
    return cudnn.flags(enabled=True, benchmark=cudnn.benchmark,
                       deterministic=cudnn.deterministic, allow_tf32=False)


def available(runtime: str) -> bool:
    """Whether the runtime's package is importable (torch always is)."""
    return runtime == "torch" or importlib.util.find_spec(runtime) is not None


def resolve_runtime(runtime: str, device: str) -> str:
    """'auto' -> torch on CUDA, else the fastest installed CPU runtime (measured order:
    openvino, onnxruntime, torch; benchmarks/features.py). Explicit choices are checked."""
    if runtime == "auto":
        if device != "cpu":
            return "torch"
        for name in ("openvino", "onnxruntime"):
            if available(name):
                return name
        log.warning("runtime 'auto': neither openvino nor onnxruntime is installed; the CNN "
                    "runs in torch eager (several times slower on CPU)")
        return "torch"
    if runtime not in RUNTIMES:
        raise ValueError(f"runtime must be 'auto' or one of {RUNTIMES}, got {runtime!r}")
    if runtime in CPU_ONLY and device != "cpu":
        raise ValueError(f"runtime {runtime!r} runs on the CPU only, but the device is "
                         f"{device!r}: use runtime 'torch' (or 'auto') for CUDA")
    if not available(runtime):
        raise ImportError(f"runtime {runtime!r} needs the Python package {runtime!r}, which is "
                          f"not installed (pip install {runtime}); or use runtime 'torch'")
    return runtime


def runtime_version(runtime: str) -> str:
    if runtime == "openvino":
        os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")  # see OpenVINORunner
    return torch.__version__ if runtime == "torch" else importlib.import_module(runtime).__version__


class GlobalNet(nn.Module):
    """Global pass: backbone tap -> GAP or GeM pooling, (1, C) (L2 normalisation follows)."""

    def __init__(self, backbone, tap: str, pooling: str, gem_p: float) -> None:
        super().__init__()
        self.backbone, self.tap, self.pooling, self.gem_p = backbone, tap, pooling, gem_p
        self.net = backbone.module  # registered: the exported graph holds its weights

    def graph(self) -> dict:
        return {"pass": "global", "tap": self.tap, "pooling": self.pooling,
                "gem_p": self.gem_p if self.pooling == "gem" else None}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.backbone.run(x, (self.tap,))[self.tap]
        if self.pooling == "gem":
            return f.clamp(min=1e-6).pow(self.gem_p).mean(dim=(2, 3)).pow(1.0 / self.gem_p)
        return f.mean(dim=(2, 3))


class LocalNet(nn.Module):
    """Local pass: backbone tap (1, C, h, w) and its score map (1, 1, h, w): the attention
    head's, or the feature L2 norm when there is no trained head."""

    def __init__(self, backbone, tap: str, attention: nn.Module | None) -> None:
        super().__init__()
        self.backbone, self.tap = backbone, tap
        self.net = backbone.module
        self.attention = attention

    def graph(self) -> dict:
        return {"pass": "local", "tap": self.tap,
                "scores": "l2-norm" if self.attention is None else "attention"}

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        f = self.backbone.run(x, (self.tap,))[self.tap]
        if self.attention is None:
            return f, f.norm(dim=1, keepdim=True)
        return f, self.attention(f)


class TorchRunner:
    """Torch eager on the configured device; outputs as float32 numpy arrays."""

    name = "torch"

    def __init__(self, nets: dict[str, nn.Module], backbone, device: str) -> None:
        self.nets, self.backbone, self.device = nets, backbone, device

    @torch.inference_mode()
    def run(self, name: str, img: np.ndarray) -> list[np.ndarray]:
        x = self.backbone.normalise(img).to(self.device)
        with float32_mode(self.device):
            out = self.nets[name](x)
        out = out if isinstance(out, tuple) else (out,)
        return [o.float().cpu().numpy() for o in out]


class _ExportedRunner:
    """Common part of the exported runtimes: per-pass model loading through the cache."""

    name = ""
    files: tuple[str, ...] = ()

    def __init__(self, nets: dict[str, nn.Module], backbone, cache_dir: Path,
                 threads: int) -> None:
        self.nets, self.backbone = nets, backbone
        self.cache_dir, self.threads = Path(cache_dir), threads
        self.version = runtime_version(self.name)
        self._models: dict[str, object] = {}
        self.entries: dict[str, Path] = {}  # pass name -> cache folder used

    def key(self, name: str) -> dict:
        net = self.nets[name]
        graph = net.graph()
        return {"format": export_cache.FORMAT, "backbone": self.backbone.name,
                "tap": f"{graph['pass']}-{graph['tap']}", "graph": graph,
                "weights_sha256": export_cache.weights_digest(net),
                "code_sha256": export_cache.code_digest(), "runtime": self.name,
                "runtime_version": self.version, "torch_version": torch.__version__,
                "shape_policy": export_cache.SHAPE_POLICY, "input": "nchw-float32-normalised"}

    def model(self, name: str):
        if name not in self._models:
            folder = export_cache.cached_export(self.cache_dir, self.key(name), self.files,
                                                lambda out: self._export(name, out))
            self.entries[name] = folder
            self._models[name] = self._load(folder)
        return self._models[name]

    def _trace(self, name: str) -> torch.jit.ScriptModule:
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            # torch 2.13 marks jit.trace deprecated; it is what OpenVINO's and the ONNX
            # exporter's TorchScript paths take (torch is pinned, tests cover the export).
            warnings.simplefilter("ignore", DeprecationWarning)
            return torch.jit.trace(self.nets[name].eval(), torch.zeros(EXAMPLE_SHAPE),
                                   check_trace=False)

    def _outputs(self, name: str) -> list[str]:
        return ["features", "scores"] if self.nets[name].graph()["pass"] == "local" \
            else ["pooled"]

    def _export(self, name: str, out: Path) -> None:
        raise NotImplementedError  # each runtime writes its own files

    def _load(self, folder: Path):
        raise NotImplementedError


class OpenVINORunner(_ExportedRunner):
    """OpenVINO CPU runtime, f32, one static-shape compiled model per input size (LRU)."""

    name = "openvino"
    files = ("model.xml", "model.bin")
    pinning = False  # threads not pinned to cores: the cores are shared with other stages

    def __init__(self, nets, backbone, cache_dir: Path, threads: int,
                 precision: str = "f32", calibration=None) -> None:
        # OpenVINO's usage telemetry is opt-out and starts at import: opt out before it (no
        # network use, no files written under ~/intel).
        os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")
        super().__init__(nets, backbone, cache_dir, threads)
        if precision not in ("f32", "bf16", "int8"):
            raise ValueError(f"OpenVINO precision must be f32, bf16 or int8, got {precision!r}")
        if precision == "int8" and calibration is None:
            raise ValueError("precision int8 needs calibration inputs for the local pass")
        self.precision, self.calibration = precision, calibration
        self.compiled_precision: str | None = None  # what the CPU plugin chose, once compiled
        import openvino as ov

        self._ov = ov
        self._core = ov.Core()
        self._compiled: OrderedDict[tuple, object] = OrderedDict()

    def _export(self, name: str, out: Path) -> None:
        traced = self._trace(name)
        with torch.inference_mode(False), torch.no_grad():
            model = self._ov.convert_model(traced, example_input=torch.zeros(EXAMPLE_SHAPE))
        # compress_to_fp16 defaults to True: it would round the weights to float16.
        self._ov.save_model(model, out / "model.xml", compress_to_fp16=False)

    def _load(self, folder: Path):
        try:
            return self._core.read_model(folder / "model.xml", folder / "model.bin")
        except RuntimeError as exc:
            raise ValueError(f"{folder / 'model.xml'}: OpenVINO cannot read it ({exc})") from exc

    def config(self) -> dict:
        # int8: the quantised ops run in int8, the rest (and the global pass) in f32
        return {"INFERENCE_PRECISION_HINT": "bf16" if self.precision == "bf16" else "f32",
                "INFERENCE_NUM_THREADS": self.threads,
                "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                "ENABLE_CPU_PINNING": self.pinning}

    def compiled(self, name: str, shape: tuple[int, ...]):
        key = (name, tuple(shape))
        if key in self._compiled:
            self._compiled.move_to_end(key)
            return self._compiled[key]
        model = self.model(name).clone()
        model.reshape(list(shape))
        compiled = self._core.compile_model(model, "CPU", self.config())
        precision = str(compiled.get_property("INFERENCE_PRECISION_HINT"))
        is_f32 = "f32" in precision or "float32" in precision
        if self.precision != "bf16" and not is_f32:
            raise ValueError(f"OpenVINO compiled the CNN in {precision}, not f32")
        if self.precision == "bf16" and is_f32 and self.compiled_precision is None:
            log.warning("CNN precision bf16 asked for, but this CPU has no native bf16: "
                        "OpenVINO runs it in f32 (outputs as the f32 default)")
        self.compiled_precision = ("int8" if self.precision == "int8" else
                                   "f32" if is_f32 else "bf16")
        self._compiled[key] = compiled
        if len(self._compiled) > MAX_COMPILED_SHAPES:
            self._compiled.popitem(last=False)
        return compiled

    def model(self, name: str):
        """The pass's model; with precision int8 the local pass quantised by NNCF on the
        calibration inputs, cached beside the f32 export (its key adds the calibration)."""
        if self.precision != "int8" or name != "local":
            return super().model(name)
        if "local-int8" not in self._models:
            base = super().model(name)
            nncf = _import_nncf()
            folder = export_cache.cached_export(self.cache_dir, self.int8_key(name, nncf),
                                                self.files,
                                                lambda out: self._quantise(nncf, base, out))
            self.entries["local-int8"] = folder
            self._models["local-int8"] = self._load(folder)
        return self._models["local-int8"]

    def int8_key(self, name: str, nncf) -> dict:
        """The f32 key plus what the quantisation depends on: NNCF, the normalisation and the
        calibration inputs themselves (they follow local_scale / min / max pixels, and a
        quantised model is only valid for its own)."""
        return dict(self.key(name), precision="int8", calibration=CALIBRATION_VERSION,
                    calibration_sha256=_arrays_digest(self.calibration()),
                    nncf_version=nncf.__version__,
                    input=[list(self.backbone.mean), list(self.backbone.std)])

    def _quantise(self, nncf, base, out: Path) -> None:
        inputs = self.calibration()
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            # its progress bars, once per cache entry
            quantised = nncf.quantize(base.clone(), nncf.Dataset(inputs),
                                      subset_size=len(inputs))
        self._ov.save_model(quantised, out / "model.xml", compress_to_fp16=False)

    def run(self, name: str, img: np.ndarray) -> list[np.ndarray]:
        x = self.backbone.normalise_numpy(img)
        res = self.compiled(name, x.shape)(x)
        # The output buffers are reused by the next call: copy.
        return [np.array(res[i], np.float32, copy=True) for i in range(len(res))]


def _arrays_digest(arrays: list[np.ndarray]) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}|{a.shape}|".encode() + a.tobytes())
    return h.hexdigest()


def _import_nncf():
    """NNCF, quiet (it logs its statistics passes at INFO), or a clear error."""
    try:
        import nncf
        from nncf.common.logging.logger import set_log_level
    except ImportError as exc:
        raise ValueError("precision int8 needs NNCF: pip install nncf (or the project's "
                         "'int8' extra), or set precision: f32 / bf16") from exc
    set_log_level(logging.ERROR)
    return nncf


class OnnxRuntimeRunner(_ExportedRunner):
    """ONNX Runtime CPU execution provider on the dynamic-size ONNX graph."""

    name = "onnxruntime"
    files = ("model.onnx",)

    def _export(self, name: str, out: Path) -> None:
        traced = self._trace(name)
        outputs = self._outputs(name)
        dynamic = {"input": {2: "height", 3: "width"}}
        dynamic.update({o: {2: "rows", 3: "cols"} for o in outputs if o != "pooled"})
        with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
            torch.onnx.export(traced, (torch.zeros(EXAMPLE_SHAPE),), str(out / "model.onnx"),
                              dynamo=False, input_names=["input"], output_names=outputs,
                              opset_version=17, dynamic_axes=dynamic)

    def _load(self, folder: Path):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = self.threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # No busy-waiting between runs: the spinning threads would take the cores from the
        # stages that run next (odometry, matching).
        so.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            return ort.InferenceSession(str(folder / "model.onnx"), so,
                                        providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ValueError(f"{folder / 'model.onnx'}: ONNX Runtime cannot load it "
                             f"({type(exc).__name__}: {exc})") from exc

    def run(self, name: str, img: np.ndarray) -> list[np.ndarray]:
        x = self.backbone.normalise_numpy(img)
        return [np.asarray(o, np.float32) for o in self.model(name).run(None, {"input": x})]


def make_runner(nets: dict[str, nn.Module], backbone, runtime: str, device: str,
                cache_dir: Path | None, threads: int | None, precision: str = "f32",
                calibration=None):
    """The runner of `nets` ({"global": GlobalNet, "local": LocalNet}) for a resolved runtime
    and device (see resolve_runtime, resolve_device); precision "bf16" / "int8": OpenVINO
    only; calibration: () -> list of local-pass inputs (1, 3, H, W), for int8."""
    if precision != "f32" and runtime != "openvino":
        raise ValueError(f"precision {precision} runs through OpenVINO only, not {runtime}")
    if runtime == "torch":
        return TorchRunner(nets, backbone, device)
    root = Path(cache_dir) if cache_dir is not None else export_cache.default_cache_dir()
    if runtime == "openvino":
        return OpenVINORunner(nets, backbone, root, cnn_threads(threads), precision,
                              calibration)
    return OnnxRuntimeRunner(nets, backbone, root, cnn_threads(threads))
