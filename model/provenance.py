"""What a result was made from: the code's commit (and whether the tree was dirty), the dataset version and the
sha256 of its manifest, every checkpoint's sha256 and the command. Every results.json and report carries it, so a
figure can be traced to its inputs and a stale one recognised."""

from __future__ import annotations

import hashlib
import inspect
import shlex
import subprocess
import sys
from pathlib import Path

from storage.layout import sha256_file
from storage.versions import Version

REPO = Path(__file__).resolve().parent.parent


def git_state(repo: Path = REPO) -> dict:
    """{"commit", "dirty"} of the working tree the code runs from; None values outside a git checkout."""

    def git(*args: str) -> str | None:
        try:
            return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True, timeout=30, check=True).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return None

    commit = git("rev-parse", "HEAD")
    status = git("status", "--porcelain", "--untracked-files=no") if commit else None
    return {"commit": commit, "dirty": None if status is None else bool(status)}


def portable(path: str | Path) -> str:
    """A path as a record others read should hold it: relative to the checkout when it lies inside it (so a committed
    result names the same file on every machine), else as given (a user's own data, wherever it is)."""
    try:
        return str(Path(path).resolve().relative_to(REPO))
    except (ValueError, OSError):
        return str(path)


def code_sha256(*objects) -> str:
    """sha256 of the source of modules, classes or functions: a cache keyed by it is dropped when that code changes."""
    h = hashlib.sha256()
    for o in objects:
        h.update(inspect.getsource(o).encode())
    return h.hexdigest()


def record(v: Version, checkpoints: list[Path] = (), argv: list[str] | None = None) -> dict:
    """The provenance block of a results.json: of the version as it was opened (its manifest's sha256 then)."""
    return git_state() | {
        "version": v.name,
        "root": portable(v.root),
        "manifest_sha256": v.manifest_sha256,
        "checkpoints": {portable(c): sha256_file(Path(c)) for c in checkpoints if c and Path(c).is_file()},
        "command": shlex.join(sys.argv if argv is None else argv),
    }


def markdown(p: dict) -> list[str]:
    """The report's provenance lines."""
    if not p:
        return []
    commit = f"`{p['commit'][:12]}`{' (dirty tree)' if p.get('dirty') else ''}" if p.get("commit") else "unknown (not a git checkout)"
    lines = ["## Provenance", "", f"- code: commit {commit}", f"- dataset: version `{p['version']}` of `{p['root']}`, manifest sha256 `{p['manifest_sha256']}`"]
    lines += [f"- checkpoint `{c}`: sha256 `{s}`" for c, s in p.get("checkpoints", {}).items()]
    if f := p.get("fit_dataset"):
        lines.append(f"- learned baselines trained on: version `{f['version']}` of `{f['root']}`, manifest sha256 `{f['manifest_sha256']}`")
    return lines + [f"- command: `{p['command']}`", ""]


LOG_FIELDS = ("when", "what", "split", "version", "manifest_sha256", "commit", "dirty", "recipe", "checkpoint_sha256", "report")


def log_scoring(log: Path, what: str, split: str, p: dict, report: Path, recipe: Path | None = None) -> None:
    """Append one line to a scoring log (benchmarks/results/test_log.tsv): when, what was scored, on which split and
    data, by which code, recipe and checkpoint. The log shows a reader how often the test homes were looked at."""
    import time

    from pipeline.atomic import write_text

    log = Path(log)
    old = log.read_text() if log.exists() else "\t".join(LOG_FIELDS) + "\n"
    recipe_id = f"{recipe} {sha256_file(Path(recipe))[:12]}" if recipe else ""
    row = {
        "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "what": what, "split": split, "version": p.get("version"),
        "manifest_sha256": (p.get("manifest_sha256") or "")[:12], "commit": (p.get("commit") or "")[:12], "dirty": p.get("dirty"),
        "recipe": recipe_id, "checkpoint_sha256": " ".join(s[:12] for s in p.get("checkpoints", {}).values()), "report": portable(report),
    }  # fmt: skip
    log.parent.mkdir(parents=True, exist_ok=True)
    write_text(log, old + "\t".join(str(row[k]) for k in LOG_FIELDS) + "\n")
