"""Package rules checked on the source: the libraries never import `slam`, and every config
model rejects unknown keys (a typo in a YAML section is an error, not a silent default)."""

from __future__ import annotations

import ast
import importlib
import inspect
import pkgutil
from pathlib import Path

import pytest
from pydantic import BaseModel

REPO = Path(__file__).resolve().parents[1]
LIBRARIES = ("loopclosure", "odometry")
PACKAGES = ("slam", "loopclosure", "odometry")


def _imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, module) of every import statement, wherever it sits (functions included)."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
    return found


def test_import_scanner_sees_nested_imports():
    """The scanner finds imports inside functions and `from slam.x import y` alike."""
    src = "import os\ndef f():\n    from slam.datasets import load_sequence\n    import slam\n"
    mods = [m for _, m in _imported_modules(ast.parse(src))]
    assert mods == ["os", "slam.datasets", "slam"]


@pytest.mark.parametrize("package", LIBRARIES)
def test_libraries_never_import_slam(package):
    files = sorted((REPO / package).rglob("*.py"))
    assert files, package
    bad = []
    for path in files:
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, mod in _imported_modules(tree):
            if mod == "slam" or mod.startswith("slam."):
                bad.append(f"{path.relative_to(REPO)}:{line}: import {mod}")
    assert not bad, "the libraries must not depend on the application:\n" + "\n".join(bad)


def _config_models() -> list[type[BaseModel]]:
    models = {}
    for package in PACKAGES:
        pkg = importlib.import_module(package)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{package}."):
            module = importlib.import_module(info.name)
            for _, obj in inspect.getmembers(module, inspect.isclass):
                if (issubclass(obj, BaseModel) and obj.__module__ == module.__name__
                        and obj.__module__.split(".")[0] in PACKAGES):
                    models[f"{obj.__module__}.{obj.__qualname__}"] = obj
    return list(models.values())


def test_every_config_model_forbids_unknown_keys():
    models = _config_models()
    names = {m.__name__ for m in models}
    # the sections named in issue 14 are among those found
    assert {"LoopPoseConfig", "GraphConfig", "LidarOdometryConfig", "OdometrySimConfig",
            "DetectorConfig", "DatasetConfig", "SlamConfig"} <= names, names
    lax = [f"{m.__module__}.{m.__qualname__}" for m in models
           if m.model_config.get("extra") != "forbid"]
    assert not lax, f"models without extra='forbid': {lax}"
    infinite = [f"{m.__module__}.{m.__qualname__}" for m in models
                if m.model_config.get("allow_inf_nan", True)]
    assert not infinite, f"models that accept inf / NaN numbers: {infinite}"
