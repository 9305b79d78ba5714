"""Small file helpers shared by the map and the export cache: content hashes, a folder
written beside its target and renamed into place, a versioned JSON header check, and the
one YAML reader of config files."""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from collections.abc import Iterator
from pathlib import Path

import yaml


def file_sha256(path: Path) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


@contextlib.contextmanager
def atomic_folder(folder: str | Path) -> Iterator[Path]:
    """Yield an empty temporary folder beside `folder`; when the block succeeds it replaces
    `folder` (an interrupted write leaves the previous one intact), else it is deleted."""
    folder = Path(folder)
    tmp = folder.with_name(f".{folder.name}.saving-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        old = folder.with_name(f".{folder.name}.old-{os.getpid()}")
        if folder.exists():
            os.replace(folder, old)
        os.replace(tmp, folder)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def read_json_header(path: Path, fmt: str, version: int | tuple[int, ...], what: str,
                     error=ValueError) -> dict:
    """A JSON file whose "format" is `fmt` and "version" is `version` (or one of them),
    else `error` naming it."""
    versions = (version,) if isinstance(version, int) else tuple(version)
    if not path.is_file():
        raise error(f"{path}: missing - {path.parent} is not a fildslam {what}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise error(f"{path}: not a {fmt} file")
    found = data.get("version")
    if isinstance(found, bool) or found not in versions:  # True == 1
        raise error(f"{path}: {what} version {found!r}, this fildslam reads version"
                    f"{'s' if len(versions) > 1 else ''} {', '.join(map(str, versions))}")
    return data


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml's safe loader, refusing a key given twice in one mapping (the last one silently
    won: e.g. a pasted `detector:` section over an existing one)."""


def _unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False):
    seen: set = set()
    for key_node, _ in node.value:  # the mapping's own keys (a merge key's may be overridden)
        if key_node.tag == "tag:yaml.org,2002:merge":
            continue
        key = loader.construct_object(key_node, deep=deep)
        if key in seen:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice in one mapping", key_node.start_mark)
        seen.add(key)
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _unique_mapping)


def read_yaml_mapping(path: str | Path, error: type[Exception] = ValueError,
                      what: str = "config") -> dict:
    """The top-level mapping of a YAML file (safe loading, no key twice); `error` naming
    the file for a missing, unreadable, non-UTF-8, invalid or non-mapping file. An empty
    (or comment-only) file is {} with a warning: every setting then stays at its default."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: {what} file not found")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise error(f"{path}: cannot read the {what} file ({exc})") from exc
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a UTF-8 text file ({exc})") from exc
    try:
        data = yaml.load(text, Loader=_UniqueKeyLoader)  # a SafeLoader subclass: safe
    except yaml.YAMLError as exc:
        raise error(f"{path}: not valid YAML ({exc})") from exc
    if data is None:
        logging.getLogger(__name__).warning("%s: the %s file is empty: every setting stays "
                                            "at its default", path, what)
        return {}
    if not isinstance(data, dict):
        raise error(f"{path}: a {what} file must be a YAML mapping at the top level")
    return data
