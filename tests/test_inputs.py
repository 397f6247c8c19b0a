"""Bad input, every command: exit 2, a message that names the input, a JSON line with --json, never a traceback, and
no work started. Run in this process (`actloc.cli.main`), so a raw exception fails the test with its traceback."""

from __future__ import annotations

import contextlib
import io
import json

import numpy as np
import pytest
import torch

from actloc.cli import main

BAD = {  # random bad values per kind of parameter
    "positive_int": ["0", "-3", "abc", "1.5", "", "nan", "1e3"],
    "count": ["-1", "x", "2.5", ""],
    "finite": ["nan", "inf", "-inf", "abc", ""],
    "hfov": ["0", "180", "200", "-5", "nan"],
    "pitch": ["95", "-91", "nan", "inf", "x"],
    "percent": ["150", "-1", "100", "a,b", "0,300"],
    "fraction": ["-0.1", "1.5", "nan", "x"],
    "positive": ["0", "-1", "nan", "inf", "x"],
    "port": ["-1", "70000", "x"],
    "choice": ["nosuch", "", "TEST"],
}


def _cases(f) -> list[tuple[list[str], str, int, str]]:
    """(command, flag, values the flag takes, kind): every checked parameter of every command, with valid other arguments."""
    scene, out = str(f["scene"]), str(f["tmp"] / "o")
    render = ["render", "--scene", scene, "--position", "0", "0", "1.5", "--out", str(f["tmp"] / "v.png")]
    label = ["label", "--scene", scene, "--map", str(f["tmp"] / "nomap"), "--out", out]
    return [
        (["scene", "generate", "--out", str(f["tmp"] / "s.glb")], "--rooms", 1, "positive_int"),
        (["scene", "generate", "--out", str(f["tmp"] / "s.glb")], "--seed", 1, "count"),
        (render, "--width", 1, "positive_int"),
        (render, "--height", 1, "positive_int"),
        (render, "--hfov", 1, "hfov"),
        (render, "--yaw", 1, "finite"),
        (render, "--pitch", 1, "pitch"),
        (render[:5] + ["--out", str(f["tmp"] / "v.png")], "--position", 3, "finite"),
        (["map", "build", "--scene", scene, "--out", out], "--points", 1, "positive_int"),
        (["map", "build", "--scene", scene, "--out", out], "--clearance", 1, "finite"),
        (["map", "build", "--scene", scene, "--out", out], "--mapper", 1, "choice"),
        (["map", "sparsify", "--map", str(f["tmp"] / "nomap"), "--out", out], "--level", 1, "percent"),
        (label, "--grid", 2, "positive_int"),
        (label, "--sparsity", 1, "percent"),
        (label, "--waypoints", 1, "positive_int"),
        (label, "--workers", 1, "positive_int"),
        (["build", "--root", out], "--scenes", 1, "positive_int"),
        (["build", "--root", out], "--grid", 2, "positive_int"),
        (["build", "--root", out], "--sparsity", 1, "percent"),
        (["build", "--root", out], "--split", 3, "fraction"),
        (["build", "--root", out], "--workers", 1, "positive_int"),
        (["build", "--root", out], "--unit-scale", 1, "positive"),
        (["build", "--root", out], "--fail-if", 1, "choice"),
        (["train", "--root", out], "--epochs", 1, "positive_int"),
        (["train", "--root", out], "--threshold", 2, "positive"),
        (["train", "--root", out], "--batch-size", 1, "positive_int"),
        (["train", "--root", out], "--lr", 1, "positive"),
        (["train", "--root", out], "--size", 1, "choice"),
        (["evaluate", "--root", out], "--split", 1, "choice"),
        (["evaluate", "--root", out], "--lwl-epochs", 1, "positive_int"),
        (["plan", "evaluate", "--root", out], "--split", 1, "choice"),
        (["predict", "--model", out, "--map", out, "--waypoints", out, "--out", out], "--batch-size", 1, "positive_int"),
        (["server", "status", "--home", out], "--port", 1, "port"),
    ]


def cli(argv: list[str]) -> tuple[int, str, str]:
    """Exit code, stdout and stderr of ``actloc ARGV`` in this process."""
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        try:
            code = main(argv)
        except SystemExit as x:  # argparse's usage errors
            code = x.code
    return code, o.getvalue(), e.getvalue()


def assert_bad_input(argv: list[str], *named: str) -> str:
    code, out, err = cli([*argv, "--json"])
    assert code == 2, (argv, code, err[-1500:])
    assert "error" in err and "Traceback" not in err, (argv, err[-1500:])
    for name in named:
        assert name in err, (argv, name, err[-1500:])
    line = json.loads(out.strip().splitlines()[-1])  # --json: the error on stdout too
    assert line["error"] and line["fix"], (argv, line)
    return err


@pytest.fixture
def files(tmp_path, marker_room):
    return {"scene": marker_room, "tmp": tmp_path}


def test_random_bad_parameters_of_every_command_are_named_with_exit_2(files):
    rng = np.random.default_rng(2026)
    cases = _cases(files)
    for trial in range(120):
        argv, flag, n, kind = cases[trial % len(cases)] if trial < len(cases) else cases[rng.integers(len(cases))]
        values = [str(v) for v in rng.choice(["1", "2", "3"], n)] if kind != "choice" else []
        bad = str(rng.choice(BAD[kind]))
        if kind == "choice":
            values = [bad]
        else:
            values[rng.integers(n)] = bad
        assert_bad_input([*argv, flag, *values], flag)
    assert not (files["tmp"] / "o").exists() and not (files["tmp"] / "v.png").exists(), "a bad parameter started work"


def test_conflicts_and_semantic_mistakes_are_refused_before_any_work(files, tmp_path):
    out = str(tmp_path / "o")
    a_file = tmp_path / "file.txt"
    a_file.write_text("not a folder")
    (tmp_path / "wp.txt").write_text("0 0 1.5\n")
    scene = str(files["scene"])
    cases = [
        (["build", "--root", out, "--meshes", str(tmp_path), "--seeds", "1,2"], "--seeds"),
        (["build", "--root", out, "--split", "0.5", "0.2", "0.1"], "--split"),
        (["build", "--root", out, "--version", "../../evil"], "--version"),
        (["build", "--root", out, "--val-seeds", "1", "--test-seeds", "1", "--seeds", "1,2,3"], "share seeds"),
        (["build", "--root", out, "--set", "map.nosuch=1"], "overrides.map.nosuch"),
        (["build", "--root", out, "--set", "nonsense"], "--set"),
        (["build", "--root", str(a_file / "sub")], "--root"),
        (["build", "--root", out, "--up", "w"], "--up"),
        (["render", "--scene", scene, "--position", "0", "0", "1.5", "--out", str(tmp_path / "a.xyz")], "a.xyz"),
        (["scene", "generate", "--out", str(a_file / "s.glb")], "file.txt"),
        (["map", "build", "--scene", scene, "--out", str(a_file)], "not a map folder"),
        (["map", "sparsify", "--map", str(tmp_path / "nomap"), "--level", "30", "--out", out], "is not a map folder"),
        (["label", "--scene", scene, "--map", str(tmp_path / "nomap"), "--out", out], "nomap"),
        (["plan", "--scene", scene], "--from"),
        (["train", "--root", out, "--version", "v1"], "is no version"),
        (["dataset", "show", "--root", out, "v1"], "is no version"),
        (["dataset", "write", "--root", out, "--scene", scene, "--map", out, "--labels", out, "--config", "{bad"], "--config"),
        (["predict", "--model", out, "--map", str(tmp_path / "nomap"), "--waypoints", str(a_file), "--out", out], "file.txt"),
        (
            ["predict", "--model", str(a_file), "--map", str(tmp_path / "nomap"), "--waypoints", str(tmp_path / "wp.txt"), "--out", out],
            "is not an ActLoc checkpoint",
        ),
    ]
    if not torch.cuda.is_available():
        cases.append((["train", "--root", out, "--device", "cuda"], "no such CUDA device"))
    for argv, named in cases:
        assert_bad_input(argv, named)
    assert not (tmp_path / "o").exists(), "a refused command left output"
    (tmp_path / "versions").mkdir()
    (tmp_path / "versions" / "v0.json").write_text("")  # an interrupted publish of an older actloc
    for op in (["show", "v0"], ["verify", "v0"], ["gc"]):
        assert_bad_input(["dataset", op[0], "--root", str(tmp_path), *op[1:]], "v0.json", "is damaged")


def test_a_full_disk_is_refused_before_a_build_and_named_where_a_write_meets_it(tmp_path, monkeypatch):
    """A full disk takes an empty file but fails the first data written, and its error names no file: the build's
    probe writes a block before Prefect starts, and an atomic write names the file it could not write."""
    import errno
    import os

    def full(fd):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    err = assert_bad_input(["build", "--root", str(tmp_path / "root")], "--root", "No space left", "Free space on its disk")
    assert "Prefect" not in err and not (tmp_path / "root").exists()
    err = assert_bad_input(["scene", "generate", "--out", str(tmp_path / "s.glb")], str(tmp_path / "s.json"), "Free space")
    assert list(tmp_path.iterdir()) == [], "a failed write left a file"


def test_server_status_says_not_running_with_exit_1_not_a_quality_gates_3(tmp_path):
    code, out, _ = cli(["server", "status", "--home", str(tmp_path), "--json"])
    assert code == 1 and json.loads(out)["running"] is False
