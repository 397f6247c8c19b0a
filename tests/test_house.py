"""The pipeline side's house rules that a reviewer would otherwise check by hand."""

import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_no_function_in_pipeline_or_flows_is_longer_than_80_lines():
    long = []
    for folder in ("pipeline", "flows"):
        for f in sorted((ROOT / folder).rglob("*.py")):  # the rooms too
            for node in ast.walk(ast.parse(f.read_text())):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and node.end_lineno - node.lineno + 1 > 80:
                    long.append(f"{f.relative_to(ROOT)}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, "split these where they have seams: " + ", ".join(long)


def test_every_stage_of_the_build_table_follows_a_stage_that_exists_and_one_stage_starts_it():
    from flows import dag

    names = [st.name for st in dag.STAGES]
    assert len(set(names)) == len(names)
    assert [st.name for st in dag.STAGES if not st.after] == ["prepare"]
    for i, st in enumerate(dag.STAGES):
        assert all(a in names[:i] for a in st.after), f"{st.name} follows a stage declared after it or missing: {st.after}"
    assert set(dag.stage_timeouts(*_configs())) == set(names)


def _configs():
    from flows.config import scene_configs

    return scene_configs(0, 8, 4, [0], [3, 6], "auto", 1.0, None, paths=1)


# A path that exists on one machine only: a home, a scratch or a workspace folder at the root of a file system
MACHINE_PATH = re.compile(r"(?<![\w>.~-])/(?:work|tmp|home|root|Users|mnt/data)/[\w.-]")


def _tracked_text() -> list[Path]:
    try:
        names = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True, timeout=60).stdout
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout: the tracked files are unknown")
    files = [ROOT / n for n in names.decode().split("\0") if n]
    return [f for f in files if f.is_file() and b"\0" not in f.read_bytes()[:8192]]  # text, not checkpoints


def test_no_tracked_file_names_a_path_of_one_machine():
    found = [f"{f.relative_to(ROOT)}:{k}: {m.group(0)}" for f in _tracked_text() if f != Path(__file__).resolve()
             for k, line in enumerate(f.read_text(errors="replace").splitlines(), 1) for m in MACHINE_PATH.finditer(line)]  # fmt: skip
    assert not found, "write these relative to the checkout or as placeholders: " + "; ".join(found[:20])


def test_the_machine_path_pattern_finds_a_workspace_path_and_not_a_roots_own_folder():
    assert MACHINE_PATH.search("--root /work/datasets/catalog") and MACHINE_PATH.search('"source": "/tmp/x/best.pt"')
    assert not MACHINE_PATH.search("<root>/work/<scene>") and not MACHINE_PATH.search("ROOT/work/x") and not MACHINE_PATH.search("~/tmp/a")


def test_a_record_names_a_file_in_the_checkout_relative_to_it_and_another_as_given(tmp_path):
    from model.provenance import portable

    assert portable(ROOT / "models" / "pretrained" / "actloc.pt") == "models/pretrained/actloc.pt"
    assert portable(tmp_path / "x.pt") == str(tmp_path / "x.pt")


def test_the_readmes_results_table_is_the_committed_results_and_a_changed_figure_shows():
    from model.reports import readme

    assert readme.main(["--check"]) == 0, "run: python -m model.reports.readme"
    results = readme.tracks()
    assert list(results)[:3] == ["procedural", "catalog", "real-stress"]
    before = readme.table(results)
    from pipeline.contract import HEADLINE

    next(iter(results.values()))["levels"]["0"]["methods"]["actloc"][HEADLINE] = 0.123  # one figure of one track
    assert readme.table(results) != before
    with pytest.raises(ValueError, match="marker"):
        readme.replaced("a README without the markers", before)


def test_the_readmes_layout_names_every_module_and_docs_architecture_every_room():
    readme = (ROOT / "README.md").read_text()
    layout = set(re.findall(r"\w+", readme[readme.index("## Layout") : readme.index("## Tests")]))
    modules = [f for pkg in ("pipeline", "model", "storage", "flows") for f in (ROOT / pkg).rglob("*.py") if f.stem != "__init__"]
    assert len(modules) > 60 and [str(f.relative_to(ROOT)) for f in modules if f.stem not in layout] == []
    arch = (ROOT / "docs" / "architecture.md").read_text()
    rooms = [d for pkg in ("pipeline", "model") for d in (ROOT / pkg).iterdir() if (d / "__init__.py").is_file()]
    assert len(rooms) >= 9 and [d.name for d in rooms if f"{d.name}/" not in arch] == []
