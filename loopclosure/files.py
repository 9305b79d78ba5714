"""Small file helpers shared by the map and the export cache: content hashes, a folder
written beside its target and renamed into place, and a versioned JSON header check."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path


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


def read_json_header(path: Path, fmt: str, version: int, what: str, error=ValueError) -> dict:
    """A JSON file whose "format" is `fmt` and "version" is `version`, else `error` naming it."""
    if not path.is_file():
        raise error(f"{path}: missing - {path.parent} is not a fildslam {what}")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict) or data.get("format") != fmt:
        raise error(f"{path}: not a {fmt} file")
    if isinstance(data.get("version"), bool) or data.get("version") != version:  # True == 1
        raise error(f"{path}: {what} version {data.get('version')}, this fildslam reads "
                    f"version {version}")
    return data
