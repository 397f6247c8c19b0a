"""The pipeline side's house rules that a reviewer would otherwise check by hand."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_no_function_in_pipeline_or_flows_is_longer_than_80_lines():
    long = []
    for folder in ("pipeline", "flows"):
        for f in sorted((ROOT / folder).glob("*.py")):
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
