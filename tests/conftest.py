"""Shared fixtures: small real scenes written to disk (procedural GLB and hand-built meshes)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pipeline.geometry import up_axis_to_z
from pipeline.scenes import scenegen
from pipeline.scenes.scenegen import SceneConfig

ACTLOC = [sys.executable, "-m", "actloc"]
ROOT = Path(__file__).resolve().parents[1]


def actloc(*args: str) -> subprocess.CompletedProcess:
    """Run the CLI as a user would (python -m actloc, the console script's module)."""
    return subprocess.run([*ACTLOC, *map(str, args)], capture_output=True, text=True, cwd=ROOT)


def box_room(size=(6.0, 6.0, 3.0), thickness=0.1) -> trimesh.Trimesh:
    """A closed room (floor, ceiling, 4 walls) as outward-facing boxes, z-up, floor top at z=0."""
    sx, sy, sz = size
    t = thickness
    parts = [
        trimesh.creation.box(extents=(sx + 2 * t, sy + 2 * t, t), transform=trimesh.transformations.translation_matrix((0, 0, -t / 2))),
        trimesh.creation.box(extents=(sx + 2 * t, sy + 2 * t, t), transform=trimesh.transformations.translation_matrix((0, 0, sz + t / 2))),
        trimesh.creation.box(extents=(t, sy, sz), transform=trimesh.transformations.translation_matrix((sx / 2 + t / 2, 0, sz / 2))),
        trimesh.creation.box(extents=(t, sy, sz), transform=trimesh.transformations.translation_matrix((-sx / 2 - t / 2, 0, sz / 2))),
        trimesh.creation.box(extents=(sx, t, sz), transform=trimesh.transformations.translation_matrix((0, sy / 2 + t / 2, sz / 2))),
        trimesh.creation.box(extents=(sx, t, sz), transform=trimesh.transformations.translation_matrix((0, -sy / 2 - t / 2, sz / 2))),
    ]
    return trimesh.util.concatenate(parts)


def colored(mesh: trimesh.Trimesh, rgb) -> trimesh.Trimesh:
    mesh = mesh.copy()
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.tile([*rgb, 255], (len(mesh.vertices), 1)).astype(np.uint8))
    return mesh


def marker(center, size=0.3) -> trimesh.Trimesh:
    return trimesh.creation.box(extents=(size, size, size), transform=trimesh.transformations.translation_matrix(center))


def export_z_up(mesh_or_scene, path: Path) -> Path:
    """Write a z-up mesh; glTF files get converted to y-up as the format requires."""
    obj = mesh_or_scene.copy()
    if path.suffix in (".glb", ".gltf"):
        obj.apply_transform(np.linalg.inv(up_axis_to_z("y")))
    data = obj.export(file_type=path.suffix[1:])
    path.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


@pytest.fixture(scope="session")
def procedural_scene(tmp_path_factory) -> Path:
    """A default-size procedural scene (4 rooms), generated once per session."""
    out = tmp_path_factory.mktemp("scene") / "scene.glb"
    scenegen.main(SceneConfig(seed=0), out)
    return out


@pytest.fixture(scope="session")
def marker_room(tmp_path_factory) -> Path:
    """A grey 6x6x3 m room with a red cube on +x, a green cube on +y and a blue cube above +x, eye height 1.5 m."""
    room = colored(box_room(), (128, 128, 128))
    red = colored(marker((2.5, 0, 1.5)), (255, 0, 0))
    green = colored(marker((0, 2.5, 1.5)), (0, 255, 0))
    blue = colored(marker((2.5, 0, 2.5)), (0, 0, 255))
    scene = trimesh.Scene([room, red, green, blue])
    return export_z_up(scene, tmp_path_factory.mktemp("marker") / "room.glb")


@pytest.fixture(scope="session")
def small_map(tmp_path_factory):
    """Two rooms, 14 mapping points (140 images), built through the CLI exactly as a user would."""
    d = tmp_path_factory.mktemp("map")
    scene = d / "scene.glb"
    out = subprocess.run(
        [*ACTLOC, "scene", "generate", "--seed", "11", "--rooms", "2", "--out", str(scene), "--json"], capture_output=True, text=True, cwd=ROOT
    )
    assert out.returncode == 0, out.stderr
    res = subprocess.run(
        [*ACTLOC, "map", "build", "--scene", str(scene), "--out", str(d / "map"), "--points", "14", "--seed", "0", "--json"],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    return d / "map", json.loads(res.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="session")
def small_labels(small_map, tmp_path_factory):
    """Labels of 2 waypoints on a 3x6 grid at sparsity 0 and 50 against the session's small map."""
    from pipeline.geometry import Grid
    from pipeline.labelling import labels
    from pipeline.labelling.labels import LabelConfig

    out = tmp_path_factory.mktemp("labels") / "labels"
    labels.main(small_map[0].parent / "scene.glb", small_map[0], out, LabelConfig(waypoints=2, grid=Grid(3, 6), workers=1, chunk=1, sparsity=(0, 50)))
    return out


def other_scene(scene: Path, folder: Path, k: int) -> Path:
    """A different scene file (different content address) with the same labelled data."""
    p = Path(folder) / f"scene{k}.glb"
    p.write_bytes(Path(scene).read_bytes() + bytes([k]) * 4)
    return p


@pytest.fixture(scope="session")
def held_out(tmp_path_factory):
    """Another scene (3 rooms, seed 12, 20 mapping points) with its own map and labels like small_labels: the held-out test scene."""
    from pipeline.geometry import Grid
    from pipeline.labelling import labels
    from pipeline.labelling.labels import LabelConfig
    from pipeline.maps import mapping
    from pipeline.maps.capture import CaptureConfig

    d = tmp_path_factory.mktemp("held_out")
    scenegen.main(SceneConfig(seed=12, rooms=3), d / "scene.glb")
    mapping.main(d / "scene.glb", d / "map", mapping.MapConfig(capture=CaptureConfig(points=20)))
    labels.main(d / "scene.glb", d / "map", d / "labels", LabelConfig(waypoints=2, grid=Grid(3, 6), workers=1, chunk=1, sparsity=(0, 50)))
    return d / "scene.glb", d / "map", d / "labels"


@pytest.fixture(scope="session")
def small_version(small_map, small_labels, held_out, tmp_path_factory):
    """A published version: train 2 and val 1 (the small labels under 3 scene addresses), test 1 held-out scene that no
    training or validation sample comes from."""
    from storage.reader import read_success
    from storage.shards import write_shard
    from storage.versions import publish

    root = tmp_path_factory.mktemp("store")
    scene = small_map[0].parent / "scene.glb"
    seen = [write_shard(root, other_scene(scene, root, k), small_map[0], small_labels, {"grid": [3, 6]}, check_scene=False) for k in range(3)]
    test = write_shard(root, *held_out, {"grid": [3, 6]})
    ids = [read_success(s)["scene_id"] for s in seen]
    publish(root, "v1", [*seen, test], splits={"train": ids[:2], "val": ids[2:], "test": [read_success(test)["scene_id"]]})
    return root, "v1"


@pytest.fixture(scope="session")
def harness():
    """Prefect's test harness: a temporary server for flows run in this process."""
    import os

    from prefect.testing.utilities import prefect_test_harness

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    with prefect_test_harness(server_startup_timeout=120):
        yield


# The test tiers (README "Tests"): `make test-fast` runs what needs no built map, label run, dataset version or Prefect
# server; a test that asks for one of these fixtures is an integration test, marked here so no test file has to say it.
INTEGRATION_FIXTURES = {"small_map", "small_labels", "small_version", "held_out", "harness", "server", "clean_build", "path_build", "located"}


def pytest_collection_modifyitems(config, items) -> None:
    for item in items:
        if INTEGRATION_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.integration)
