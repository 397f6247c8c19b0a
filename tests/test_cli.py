"""The `actloc` console script: --json summaries on stdout, clear errors and exit codes."""

import json
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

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
    err = json.loads(r.stdout)  # --json: the error as one JSON line on stdout too
    assert err["input"].endswith("missing.glb") and err["fix"] and "not found" in err["error"]


def test_a_file_that_is_no_checkpoint_is_named_in_a_clear_error(tmp_path):
    notes = tmp_path / "notes.txt"
    notes.write_text("not a model\n")
    wp = tmp_path / "wp.txt"
    wp.write_text("0 0 1\n")
    from .test_inputs import cli  # in this process: the same main as the console script, without a Python start each

    for model in (notes, tmp_path / "missing.pt"):
        code, _, err = cli(["predict", "--model", str(model), "--map", str(tmp_path), "--waypoints", str(wp), "--out", str(tmp_path / "o")])
        assert code == 2 and str(model) in err and "checkpoint" in err and "Traceback" not in err, err
    code, _, err = cli(["predict", "--model", str(notes), "--map", str(tmp_path), "--waypoints", str(notes), "--out", str(tmp_path / "o")])
    assert code == 2 and str(notes) in err and "waypoints" in err and "Traceback" not in err, err


def test_python_dash_m_actloc_and_help_prints_the_preset_defaults():
    from flows.presets import DEFAULT

    r = subprocess.run([sys.executable, "-m", "actloc", "build", "--help"], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    text = " ".join(r.stdout.split())
    assert f"(default {DEFAULT.scenes})" in text and f"(default {DEFAULT.waypoints})" in text and DEFAULT.root in text


def test_presets_fill_only_what_is_not_given():
    from flows import presets
    from pipeline.errors import InputError

    got = presets.fill("default", {"scenes": 9, "waypoints": None, "meshes": "m"}, presets.BUILD_FIELDS)
    assert got["scenes"] == 9 and got["waypoints"] == presets.DEFAULT.waypoints and got["root"] == presets.DEFAULT.root and got["meshes"] == "m"
    with pytest.raises(InputError, match="--preset"):
        presets.get("nope")
    b = presets.get("benchmark")
    assert presets.fill("benchmark", {}, presets.BUILD_FIELDS)["split"] == b.split and b.root != presets.DEFAULT.root


def test_held_out_seeds_or_names_fix_the_split_and_bad_ones_are_refused():
    from flows.build import _fixed_splits
    from flows.dag import SceneRun
    from pipeline.errors import InputError

    def split(scenes, val=(), test=(), val_scenes=(), test_scenes=()):
        return _fixed_splits(scenes, {"val_seeds": val, "test_seeds": test, "val_scenes": val_scenes, "test_scenes": test_scenes})

    scenes = [SceneRun(f"seed{k}", {"kind": "procedural", "seed": k, "rooms": 4}, scene_id=f"id{k}") for k in (5, 1, 7, 3)]
    assert split(scenes, (7,), (3, 5)) == {"train": ["id1"], "val": ["id7"], "test": ["id5", "id3"]}
    assert split(scenes) is None  # the seeded fractions then
    with pytest.raises(InputError, match="share seeds"):
        split(scenes, (7,), (7, 3))
    with pytest.raises(InputError, match=r"seeds \[9\]"):
        split(scenes, (9,), (3,))
    homes = [SceneRun(f"00{i}-{n}", {"kind": "mesh", "path": f"{n}.sh3d"}, scene_id=f"id-{n}", name=n) for i, n in enumerate(("flat", "house", "loft"))]
    with pytest.raises(InputError, match="meshes"):
        split(homes, (1,))
    assert split(homes, val_scenes=("loft",), test_scenes=("flat",)) == {"train": ["id-house"], "val": ["id-loft"], "test": ["id-flat"]}
    with pytest.raises(InputError, match=r"scenes \['villa'\]"):
        split(homes, test_scenes=("villa",))
    with pytest.raises(InputError, match="share scenes"):
        split(homes, val_scenes=("flat",), test_scenes=("flat",))
    with pytest.raises(InputError, match="both given"):
        split(scenes, (7,), test_scenes=("seed3",))


def test_the_benchmark_holds_out_six_test_homes_and_planning_scores_only_held_out_homes():
    from flows import presets

    b, p = presets.get("benchmark"), presets.get("planning")
    held_out = set(b.val_seeds) | set(b.test_seeds)
    assert len(b.test_seeds) >= 6 and b.val_seeds and held_out <= set(b.seeds) and not set(b.val_seeds) & set(b.test_seeds)
    assert len(set(b.seeds) - held_out) >= 10  # training homes
    assert set(p.val_seeds) <= set(b.val_seeds) and set(p.seeds) == set(p.val_seeds) | set(p.test_seeds)
    assert not set(p.seeds) & (set(b.seeds) - held_out) and p.rooms == b.rooms  # never a home the benchmark trains on


@pytest.mark.slow
def test_explicit_seeds_name_the_procedural_scenes():
    from flows.build import _sources
    from pipeline.errors import InputError

    assert [(label, src["seed"]) for label, src in _sources(1, 0, 4, None, (1006, 1004))] == [("seed1006", 1006), ("seed1004", 1004)]
    assert [label for label, _ in _sources(2, 7, 4, None)] == ["seed7", "seed8"]
    with pytest.raises(InputError, match="seeds"):
        _sources(1, 0, 4, None, (3, 3))


def test_scene_commands_take_the_maps_up_axis_and_units_unless_told(tmp_path):
    import argparse
    import json

    from actloc.common import scene_frame
    from pipeline.errors import InputError

    def args(up=None, unit_scale=None):
        return argparse.Namespace(up=up, unit_scale=unit_scale)

    assert scene_frame(args()) == ("auto", 1.0)
    assert scene_frame(args("z", 0.01)) == ("z", 0.01)
    (tmp_path / "config.json").write_text(json.dumps({"up": "auto", "unit_scale": 0.01}))
    assert scene_frame(args(), tmp_path) == ("auto", 0.01)  # a map of a mesh in centimetres: labelled in centimetres
    assert scene_frame(args("y"), tmp_path) == ("y", 0.01)
    with pytest.raises(InputError, match="was built with auto / 0.01"):
        scene_frame(args(unit_scale=1.0), tmp_path)
    (tmp_path / "config.json").write_text(json.dumps({"up": "z", "unit_scale": 1.0}))
    with pytest.raises(InputError, match="--up"):
        scene_frame(args("y"), tmp_path)


def test_waypoint_files_as_people_write_them(tmp_path):
    """Comments after the values, a header line and a UTF-8 BOM are skipped; ids are names or whole numbers, each once."""
    from pipeline.contract import read_waypoint_ids
    from pipeline.errors import InputError

    f = tmp_path / "w.txt"
    f.write_text("\ufeffid,x,y,z\n# the kitchen\n3, 5.63, 1.54, 1.0  # first\n7 1 2 0.5\n", encoding="utf-8")
    ids, w = read_waypoint_ids(f)
    assert ids == ["3", "7"] and w.tolist() == [[5.63, 1.54, 1.0], [1.0, 2.0, 0.5]]
    f.write_text("x y z\n5.63 1.54 1.0 # first\n")
    assert read_waypoint_ids(f)[1].tolist() == [[5.63, 1.54, 1.0]]
    f.write_text("kitchen 1 2 3\nw1 4 5 6\n")
    assert read_waypoint_ids(f)[0] == ["kitchen", "w1"]
    for bad, what in (("1.5 1 2 3\n", "names or whole numbers"), ("-2 1 2 3\n", "coordinate"), ("1 1 2 3\n1 4 5 6\n", "repeat")):
        f.write_text(bad)
        with pytest.raises(InputError, match=what):
            read_waypoint_ids(f)
