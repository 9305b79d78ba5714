"""The sweep grid file: configurations x sequences, typed and checked before any work.

A grid YAML (every field below; unknown fields are an error naming the file and the field)::

    mode: loops                # loops: the detector alone (`fildslam loops`); run: the pipeline
    config: base.yaml          # optional base config (relative to the grid file) or a preset
    set:                       # optional overrides of every cell, dotted config paths
      detector.psi_s: 15
    grid:                      # the cartesian product of these values ...
      detector.min_inliers: [20, 40]
    configs:                   # ... and / or explicitly named override sets
      - {name: strict, set: {detector.min_inliers: 60}}
    sequences:
      - {name: town, kind: kitti, path: data/town, sequence: "00", stride: 3}
    cpus_per_cell: 1           # Ray CPUs of one cell = its thread budget (slam/threads.py)

Override paths address the whole-run config (`fildslam dump-config`): `detector.*` in loops
mode, any section in run mode. A sequence's `max_frames` (and, in run mode, `odometry`)
override the config's `run` section; `stride` is for loops mode, `odometry` and `options`
(loader options, e.g. rosbag topics) for run mode. Paths are checked here (a typo is a grid error); values are
checked per cell (`cell_config`), so one bad value fails its cells only.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from loopclosure.files import read_yaml_mapping
from slam.config import OdometryKind, SlamConfig


class GridError(ValueError):
    """The grid file cannot be used; the message names the file and the field."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class SequenceSpec(_Strict):
    """One dataset sequence of the sweep."""

    name: str | None = Field(None, description="table / folder name; default kind-dir-sequence")
    kind: str = Field(description="dataset kind: kitti, folder, euroc, scans, rosbag")
    path: Path = Field(description="dataset root; relative paths are from the grid file")
    sequence: str = "00"
    gt: Path | None = Field(None, description="loop ground truth (.mat/.npy/.txt)")
    stride: int = Field(1, ge=1, description="loops mode: every N-th frame")
    max_frames: int | None = Field(None, ge=1)
    odometry: OdometryKind | None = Field(None, description="run mode: overrides run.odometry")
    options: dict[str, Any] = Field(default_factory=dict, description="loader options")

    @field_validator("sequence", mode="before")
    @classmethod
    def _as_text(cls, v: Any) -> Any:
        return str(v) if isinstance(v, int) else v


class NamedConfig(_Strict):
    """An explicit configuration: a name and its overrides."""

    name: str
    set: dict[str, Any] = Field(default_factory=dict)


class PlotSpec(_Strict):
    """What the sweep plot shows; defaults: the first grid key against the mode's metric."""

    x: str | None = None
    y: str | None = None


class GridFile(_Strict):
    """The whole grid file."""

    mode: Literal["loops", "run"] = "loops"
    config: str | None = Field(None, description="base config file or detector preset name")
    set: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, list[Any]] = Field(default_factory=dict)
    configs: list[NamedConfig] = Field(default_factory=list)
    sequences: list[SequenceSpec] = Field(min_length=1)
    cpus_per_cell: int = Field(1, ge=1)
    retries: int = Field(0, ge=0, description="Ray retries of a cell whose worker died")
    plot: PlotSpec = Field(default_factory=PlotSpec)


class Cell(_Strict):
    """One (configuration, sequence) of the sweep, ready to run."""

    name: str
    config_name: str
    sequence_name: str
    mode: Literal["loops", "run"]
    overrides: dict[str, Any]
    config: dict[str, Any] | None = Field(description="the validated config; None if invalid")
    config_error: str | None = None
    sequence: SequenceSpec
    cpus: int
    spec_hash: str


class Grid(_Strict):
    """A loaded grid: its file, the parsed fields and the expanded cells."""

    path: Path
    spec: GridFile
    cells: list[Cell]

    @property
    def swept_keys(self) -> list[str]:
        """Override paths that differ between configurations (the table's parameter columns)."""
        keys: list[str] = list(self.spec.grid)
        for c in self.spec.configs:
            keys += [k for k in c.set if k not in keys]
        return keys


_SAFE = re.compile(r"[^A-Za-z0-9._=+-]+")


def _slug(text: str) -> str:
    text = _SAFE.sub("-", text).strip("-.") or "x"
    if len(text) > 80:
        text = text[:60] + "-" + hashlib.sha1(text.encode()).hexdigest()[:10]
    return text


def _fail(path: Path, field: str, msg: str) -> GridError:
    return GridError(f"{path}: field '{field}': {msg}")


def read_grid_file(path: str | Path) -> GridFile:
    """Parse and type-check a grid YAML; GridError names the file and the bad field."""
    path = Path(path)
    data = read_yaml_mapping(path, GridError, "grid")
    try:
        return GridFile.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        field = ".".join(str(p) for p in err["loc"]) or "(top level)"
        more = f" (and {exc.error_count() - 1} more errors)" if exc.error_count() > 1 else ""
        raise _fail(path, field, err["msg"] + more) from exc


def base_config(spec: GridFile, grid_path: Path) -> dict[str, Any]:
    """The base whole-run config as a JSON dict (`config`: a file, a preset, or defaults)."""
    from loopclosure.config import DetectorConfig
    from loopclosure.presets import PRESETS, get_preset

    name = spec.config
    if name is None:
        return SlamConfig().model_dump(mode="json")
    if name in PRESETS:
        return SlamConfig(detector=get_preset(name)).model_dump(mode="json")
    file = Path(name) if Path(name).is_absolute() else grid_path.parent / name
    try:
        if spec.mode == "loops":
            return {"detector": DetectorConfig.from_yaml(file).model_dump(mode="json")}
        return SlamConfig.from_yaml(file).model_dump(mode="json")
    except Exception as exc:
        raise _fail(grid_path, "config", str(exc)) from exc


def _check_key(base: dict, key: str, mode: str, grid_path: Path, field: str) -> None:
    parts = key.split(".")
    if mode == "loops" and parts[0] != "detector":
        raise _fail(grid_path, field, f"'{key}': loops mode sweeps detector.* keys only")
    node: Any = base
    for i, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:i]) or "the config"
            known = ", ".join(sorted(node)) if isinstance(node, dict) else "none (a value)"
            raise _fail(grid_path, field, f"'{key}': {where} has no '{part}' (known: {known})")
        node = node[part]


def apply_overrides(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """A deep copy of `base` with each dotted key set to its value."""
    out = json.loads(json.dumps(base))
    for key, value in overrides.items():
        node = out
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value
    return out


def cell_config(mode: str, config: dict[str, Any]) -> dict[str, Any]:
    """Validate a cell's config dict (DetectorConfig in loops mode, SlamConfig in run mode)."""
    if mode == "loops":
        from loopclosure.config import DetectorConfig

        return {"detector": DetectorConfig.model_validate(config["detector"])
                .model_dump(mode="json")}
    return SlamConfig.model_validate(config).model_dump(mode="json")


def _config_sets(spec: GridFile) -> list[tuple[str, dict[str, Any]]]:
    """(name, overrides) of every configuration: the grid product, then the named ones."""
    sets: list[tuple[str, dict[str, Any]]] = []
    if spec.grid:
        keys = list(spec.grid)
        leaves = [k.split(".")[-1] for k in keys]
        labels = leaves if len(set(leaves)) == len(leaves) else keys
        for values in itertools.product(*spec.grid.values()):
            name = "_".join(f"{lab}={v if isinstance(v, str) else json.dumps(v)}"
                            for lab, v in zip(labels, values, strict=True))
            sets.append((_slug(name), dict(zip(keys, values, strict=True))))
    sets += [(_slug(c.name), dict(c.set)) for c in spec.configs]
    return sets or [("base", {})]


def _sequence_name(s: SequenceSpec) -> str:
    return _slug(s.name or f"{s.kind}-{s.path.name}-{s.sequence}")


def load_grid(path: str | Path) -> Grid:
    """Read the grid file and expand it into cells (GridError for anything wrong in it)."""
    path = Path(path).resolve()
    spec = read_grid_file(path)
    base = base_config(spec, path)
    for key in spec.set:
        _check_key(base, key, spec.mode, path, f"set.{key}")
    for key, values in spec.grid.items():
        _check_key(base, key, spec.mode, path, f"grid.{key}")
        if not values:
            raise _fail(path, f"grid.{key}", "needs at least one value")
    for i, c in enumerate(spec.configs):
        for key in c.set:
            _check_key(base, key, spec.mode, path, f"configs.{i}.set.{key}")
    sets = _config_sets(spec)
    _unique(path, "configs", [n for n, _ in sets])
    sequences = []
    for i, s in enumerate(spec.sequences):
        _check_mode_fields(path, i, s, spec.mode)
        root = s.path if s.path.is_absolute() else (path.parent / s.path).resolve()
        gt = None if s.gt is None else (s.gt if s.gt.is_absolute() else path.parent / s.gt)
        sequences.append(s.model_copy(update={"path": root, "gt": gt}))
    _unique(path, "sequences", [_sequence_name(s) for s in sequences])
    cells = []
    for (cname, overrides), seq in itertools.product(sets, sequences):
        merged = {**spec.set, **overrides}
        config, error = None, None
        try:
            config = cell_config(spec.mode, apply_overrides(base, merged))
        except ValidationError as exc:
            error = (f"{path}: config '{cname}' ({', '.join(merged) or 'no overrides'}): "
                     f"invalid value: {exc}")
        sname = _sequence_name(seq)
        key = {"mode": spec.mode, "config": config, "overrides": merged,
               "sequence": seq.model_dump(mode="json")}
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode())
        cells.append(Cell(name=f"{cname}__{sname}", config_name=cname, sequence_name=sname,
                          mode=spec.mode, overrides=merged, config=config, config_error=error,
                          sequence=seq, cpus=spec.cpus_per_cell,
                          spec_hash=digest.hexdigest()[:16]))
    grid = Grid(path=path, spec=spec, cells=cells)
    _check_plot_keys(grid)
    return grid


def _check_plot_keys(grid: Grid) -> None:
    """plot.x / plot.y must name a table column: an unknown one drew every point at one
    place (x) or no plot at all (y)."""
    from slam.sweeps.table import columns

    known = columns(grid)
    for field in ("x", "y"):
        key = getattr(grid.spec.plot, field)
        if key is not None and key not in known:
            raise _fail(grid.path, f"plot.{field}",
                        f"'{key}' is not a column of this sweep's table (known: "
                        f"{', '.join(known)})")


def _check_mode_fields(path: Path, i: int, s: SequenceSpec, mode: str) -> None:
    """Sequence fields the mode would silently ignore are errors."""
    ignored = ({"odometry": s.odometry, "options": s.options} if mode == "loops"
               else {"stride": s.stride != 1})
    for name, value in ignored.items():
        if value:
            raise _fail(path, f"sequences.{i}.{name}", f"not used in {mode} mode")


def _unique(path: Path, field: str, names: list[str]) -> None:
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise _fail(path, field, f"names must be unique; repeated: {', '.join(dup)}")
