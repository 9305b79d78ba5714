"""On-disk cache of the CNN exported for a fast runtime (OpenVINO IR, ONNX), so the trace and
conversion run once per machine, not once per process.

An entry is a folder named by a hash of its key: the weights' digest (every tensor of the
module as loaded, after BatchNorm folding), backbone, tap, runtime and its version, torch's
version, the shape policy and this file's format. It holds the model files and a
`manifest.json` with the full key and each file's size and SHA-256. An entry is built in a
temporary folder and renamed into place (atomic on POSIX), so a reader never sees half an
entry. On load the manifest's key and every file's hash are checked: a truncated, corrupt or
foreign entry is logged (naming the file) and rebuilt, never used.

The cache folder: `FeatureConfig.cache_dir`, else `$FILDSLAM_CACHE_DIR`, else
`$XDG_CACHE_HOME/fildslam`, else `~/.cache/fildslam`.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from loopclosure.files import file_sha256

log = logging.getLogger(__name__)

FORMAT = "fildslam-cnn-export-v1"
SHAPE_POLICY = "dynamic-hw"  # one graph for every input size (SAME padding kept symbolic)
MANIFEST = "manifest.json"
CACHE_ENV = "FILDSLAM_CACHE_DIR"
# Number of exports (trace + conversion) this process ran, per runtime: a cache hit adds none.
EXPORT_COUNT: Counter[str] = Counter()


def default_cache_dir() -> Path:
    """$FILDSLAM_CACHE_DIR, else $XDG_CACHE_HOME/fildslam, else ~/.cache/fildslam."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base).expanduser() / "fildslam"


#: the modules whose code defines an exported graph (the nets, their padding and taps, the
#: export itself): an edit to any of them must not be served an old graph from the cache
GRAPH_SOURCES = ("efficientnet.py", "resnet.py", "backbones.py", "runtime.py",
                 "export_cache.py", "calibration.py")


@functools.cache
def code_digest() -> str:
    """SHA-256 over the source of GRAPH_SOURCES (part of every cache key)."""
    h = hashlib.sha256()
    for name in GRAPH_SOURCES:
        h.update(name.encode() + b"|" + (Path(__file__).parent / name).read_bytes())
    return h.hexdigest()


def weights_digest(module: nn.Module) -> str:
    """SHA-256 over every state-dict entry (name, dtype, shape, bytes) of `module`."""
    h = hashlib.sha256()
    for name, value in sorted(module.state_dict().items()):
        t = value.detach().cpu().contiguous()
        h.update(f"{name}|{t.dtype}|{tuple(t.shape)}|".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()


def entry_name(key: dict) -> str:
    digest = hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:20]
    return f"{key['backbone']}-{key['tap']}-{key['runtime']}-{digest}"


def check_entry(folder: Path, key: dict, files: tuple[str, ...]) -> str | None:
    """None when `folder` is a complete entry for `key`, else what is wrong (naming the file)."""
    manifest = folder / MANIFEST
    if not manifest.is_file():
        return f"{manifest}: missing"
    try:
        meta = json.loads(manifest.read_text())
    except (OSError, ValueError) as exc:
        return f"{manifest}: unreadable ({exc})"
    if not isinstance(meta, dict) or meta.get("key") != key:
        return f"{manifest}: a foreign entry (its key differs from {key})"
    listed = meta.get("files")
    if not isinstance(listed, dict):
        return f"{manifest}: no file list"
    for name in files:
        path, info = folder / name, listed.get(name)
        if not isinstance(info, dict) or not path.is_file():
            return f"{path}: missing"
        if path.stat().st_size != info.get("bytes"):
            return (f"{path}: {path.stat().st_size} bytes, the manifest says {info.get('bytes')} "
                    "(truncated or replaced)")
        if file_sha256(path) != info.get("sha256"):
            return f"{path}: SHA-256 differs from the manifest (corrupt)"
    return None


def cached_export(root: Path, key: dict, files: tuple[str, ...],
                  export: Callable[[Path], None]) -> Path:
    """The verified entry folder for `key` under `root`; runs `export(folder)` (which writes
    `files` there) when there is none or the one there fails its check."""
    root = Path(root)
    try:
        root.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ValueError(f"cache_dir {root}: cannot create it ({exc}); set "
                         f"FeatureConfig.cache_dir or ${CACHE_ENV} to a writable folder") from exc
    folder = root / entry_name(key)
    problem = check_entry(folder, key, files) if folder.exists() else "absent"
    if problem is None:
        return folder
    if problem != "absent":
        log.warning("CNN export cache: %s; rebuilding the entry", problem)
    tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{folder.name}-", dir=root))
    try:
        export(tmp)
        EXPORT_COUNT[key["runtime"]] += 1
        meta = {"key": key, "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
                "files": {n: {"bytes": (tmp / n).stat().st_size,
                              "sha256": file_sha256(tmp / n)} for n in files}}
        (tmp / MANIFEST).write_text(json.dumps(meta, indent=1))
        _replace(tmp, folder)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    problem = check_entry(folder, key, files)
    if problem is not None:
        raise ValueError(f"CNN export cache: the entry just written is not valid: {problem}")
    return folder


def _replace(tmp: Path, folder: Path) -> None:
    """Rename `tmp` to `folder`, moving a stale `folder` aside first; if another process put a
    valid entry there meanwhile, its entry is kept (the caller checks it)."""
    if folder.exists():
        stale = Path(tempfile.mkdtemp(prefix=f".stale-{folder.name}-", dir=folder.parent))
        try:
            os.rename(folder, stale / "entry")
        except OSError:
            pass  # someone else moved it first
        shutil.rmtree(stale, ignore_errors=True)
    try:
        os.rename(tmp, folder)
    except OSError:
        if not folder.exists():
            raise
