"""One entry point for every dataset: `load_sequence(kind, path, **options) -> Sequence`.

Loaders live in a registry so that other packages add kinds with `register_loader`. The
"synthetic" kind is registered by `slam.datasets.synthetic` when that package is imported,
which `load_sequence` does on first use of the kind (kept lazy: it pulls in rendering code).
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from pathlib import Path

from slam.datasets.base import Sequence

Loader = Callable[..., Sequence]

_LOADERS: dict[str, Loader] = {}
_LAZY_MODULES = {"synthetic": "slam.datasets.synthetic"}


def register_loader(kind: str, loader: Loader) -> None:
    """Make `load_sequence(kind, path, **options)` call `loader(path, **options)`."""
    if not kind or not kind.isidentifier():
        raise ValueError(f"loader kind must be an identifier, got {kind!r}")
    _LOADERS[kind] = loader


def _register_builtins() -> None:
    from slam.datasets.euroc import load_euroc
    from slam.datasets.folder import load_folder
    from slam.datasets.kitti import load_kitti
    from slam.datasets.rosbag import load_rosbag
    from slam.datasets.scans import load_scans

    for kind, fn in (
        ("kitti", load_kitti),
        ("folder", load_folder),
        ("euroc", load_euroc),
        ("scans", load_scans),
        ("rosbag", load_rosbag),
    ):
        _LOADERS.setdefault(kind, fn)


def available_kinds() -> list[str]:
    """Registered kinds plus those registered on import (e.g. "synthetic")."""
    _register_builtins()
    return sorted(set(_LOADERS) | set(_LAZY_MODULES))


def get_loader(kind: str) -> Loader:
    """The loader of `kind`, importing its package first when it registers lazily."""
    _register_builtins()
    if kind not in _LOADERS and kind in _LAZY_MODULES:
        importlib.import_module(_LAZY_MODULES[kind])
        if kind not in _LOADERS:
            raise ValueError(
                f"dataset kind {kind!r}: {_LAZY_MODULES[kind]} was imported but did not call "
                f"register_loader({kind!r}, ...)"
            )
    if kind not in _LOADERS:
        raise ValueError(f"unknown dataset kind {kind!r}; known: {', '.join(available_kinds())}")
    return _LOADERS[kind]


def load_sequence(kind: str, path: str | Path, **options) -> Sequence:
    """Open the dataset at `path` with the loader of `kind`; unknown options are an error."""
    loader = get_loader(kind)
    params = inspect.signature(loader).parameters
    if not any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        accepted = [n for n, p in params.items() if p.kind is inspect.Parameter.KEYWORD_ONLY]
        unknown = sorted(set(options) - set(accepted))
        if unknown:
            raise ValueError(
                f"dataset kind {kind!r} does not take option(s) {unknown}; it takes {accepted}"
            )
    return loader(Path(path), **options)
