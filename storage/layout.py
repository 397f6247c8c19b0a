"""Where things live under a dataset root, the schema version, and content hashing."""

from __future__ import annotations

import hashlib
import json
import subprocess
from pathlib import Path

SCHEMA_VERSION = 1
SUCCESS = "_SUCCESS.json"
TMP_PREFIX = ".tmp-"


def scenes_dir(root: Path) -> Path:
    return Path(root) / "scenes"


def versions_dir(root: Path) -> Path:
    return Path(root) / "versions"


def sha256_file(path: Path, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def content_id(obj) -> str:
    """A short stable id of a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def code_version() -> str:
    """Package version plus the git commit when run from a checkout."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        v = version("actloc")
    except PackageNotFoundError:
        v = "0+unknown"
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=Path(__file__).parent, timeout=5)
        if rev.returncode == 0:
            v += f"+g{rev.stdout.strip()}"
    except (OSError, subprocess.SubprocessError):
        pass
    return v


def check_schema(found: int, what: str | Path) -> None:
    from pipeline.errors import InputError

    if found > SCHEMA_VERSION:
        raise InputError(what, f"was written with store schema version {found}, newer than this reader's {SCHEMA_VERSION}", "Upgrade actloc to read it.")
