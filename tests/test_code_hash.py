"""The stage code hash that keys Prefect's cache: a move between pipeline's rooms keeps it, a changed line drops it."""

import re
import shutil
from pathlib import Path

from flows.dag import code_hash, stage_code_hash

REPO = Path(__file__).resolve().parents[1]


def _copy(tmp: Path) -> Path:
    shutil.copytree(REPO / "pipeline", tmp / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    (tmp / "storage").mkdir()
    for f in ("layout.py", "shards.py"):
        shutil.copy(REPO / "storage" / f, tmp / "storage" / f)
    return tmp


def test_moving_a_stage_into_a_room_and_rewording_its_docs_keeps_the_cache_and_a_changed_line_drops_it(tmp_path):
    top = _copy(tmp_path)
    before = code_hash(top)
    assert before == stage_code_hash()  # the checkout's own, as the build's tasks key it
    # move the errors module into a room of its own, with a docstring-only __init__, every import of it rewritten
    src = next(top.rglob("errors.py"))
    room = top / "pipeline" / "moved_room"
    room.mkdir()
    (room / "__init__.py").write_text('"""A room."""\n')
    moved = room / "errors.py"
    src.rename(moved)
    text = moved.read_text()
    moved.write_text(text.replace('"""', '"""Reworded. ', 1) + "\n# a comment\n")
    rewritten = 0
    for f in top.rglob("*.py"):
        t = f.read_text()
        new = re.sub(r"from (\.+|pipeline\.)(?:[a-z_]+\.)*errors import", "from pipeline.moved_room.errors import", t)
        if new != t:
            f.write_text(new)
            rewritten += 1
    assert rewritten > 10
    assert code_hash(top) == before
    # a changed line of code, in a module of pipeline/ or in the shard writer, drops the cache
    geometry = next(top.rglob("geometry.py"))
    geometry.write_text(geometry.read_text() + "\nEXTRA = 1\n")
    changed = code_hash(top)
    assert changed != before
    shards = top / "storage" / "shards.py"
    shards.write_text(shards.read_text() + "\nEXTRA = 2\n")
    assert code_hash(top) != changed
