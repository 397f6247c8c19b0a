"""The `actloc` console script: --json summaries on stdout, clear errors and exit codes."""

import json
import subprocess
import sys
from pathlib import Path

import cv2

ACTLOC = str(Path(sys.executable).parent / "actloc")  # the console script installed beside this interpreter


def run(*args):
    return subprocess.run([ACTLOC, *args], capture_output=True, text=True)


def test_scene_generate_json(tmp_path):
    r = run("scene", "generate", "--seed", "2", "--rooms", "3", "--out", str(tmp_path / "s.glb"), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["path"] == str(tmp_path / "s.glb") and d["rooms"] == 3 and d["triangles"] > 500
    assert Path(d["path"]).stat().st_size > 10_000


def test_render_writes_the_image(tmp_path, marker_room):
    out = tmp_path / "v.png"
    r = run("render", "--scene", str(marker_room), "--position", "0", "0", "1.5", "--yaw", "0", "--pitch", "0", "--out", str(out), "--json")
    assert r.returncode == 0, r.stderr
    img = cv2.imread(str(out))
    assert img.shape == (320, 320, 3)
    b, g, rr = img[160, 160]
    assert rr > 200 and g < 50 and b < 50  # the red marker on +x


def test_bad_input_exit_code_and_message(tmp_path):
    r = run("map", "build", "--scene", str(tmp_path / "missing.glb"), "--out", str(tmp_path / "m"), "--json")
    assert r.returncode == 2
    assert "missing.glb" in r.stderr and "not found" in r.stderr
    assert r.stdout == ""
