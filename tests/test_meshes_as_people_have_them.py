"""Meshes as people have them: one procedural home written the ways third-party exports come, each mapped with
the defaults as `actloc map build` would (free space, capture, SfM and its gate), side by side with the home as
generated, and every one must pass the map gate (a row that fails says why). Marked slow: six SfM maps.

  reference      the generated glb
  obj-cm-y-up    OBJ + MTL + PNGs, y up, centimetres (read with --unit-scale 0.01; the up axis is told by geometry)
  careless       glb without ceilings, a third of the surfaces wound away from the room, drawn double-sided
  two-storeys    glb of the home stacked on itself (HM3D homes have storeys)
  dense          glb subdivided to at least --triangles (x4 per step: 2.1M; an HM3D/Replica-sized mesh, same look)
  replica-like   that mesh as one z-up PLY with colours per vertex only, sampled from the textures (Replica's
                 mesh.ply; coarser than Replica's ~1 cm vertices, so less texture survives)

The dense variants are subdivided to over 100k triangles here (x4 per step), enough for the loaders' and free space's
paths that a large mesh takes; the full-size check is ``variants(seed, 2_000_000, out)`` with ``map_one`` by hand.
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np
import pytest

from model.reports.tables import print_grid


def _trimesh(part, faces=None, dz: float = 0.0):
    import trimesh
    from PIL import Image

    v = part.vertices.astype(np.float64) + [0.0, 0.0, dz]
    faces = part.faces if faces is None else faces
    textured = part.uv is not None and part.texture is not None
    # flat parts get a one-pixel texture: trimesh's OBJ writer numbers uvs wrongly after a part without any
    tex = part.texture if textured else np.full((1, 1, 3), 255, np.uint8)
    uv = part.uv if textured else np.zeros((len(v), 2))
    factor = [*(int(255 * c) for c in part.base_color), 255]
    mat = trimesh.visual.material.PBRMaterial(baseColorTexture=Image.fromarray(tex), baseColorFactor=factor, doubleSided=True)
    return trimesh.Trimesh(v, faces, visual=trimesh.visual.TextureVisuals(uv=uv, material=mat), process=False)


def _write_glb(meshes: list, path: Path) -> Path:
    import trimesh

    from pipeline.geometry import up_axis_to_z

    scene = trimesh.Scene(meshes)
    scene.apply_transform(np.linalg.inv(up_axis_to_z("y")))
    path.write_bytes(scene.export(file_type="glb"))
    return path


def variants(seed: int, triangles: int, out: Path) -> dict[str, tuple[Path, dict]]:
    """name -> (file, load_scene keyword arguments)."""
    import trimesh

    from benchmarks.render import subdivided
    from pipeline.geometry import up_axis_to_z
    from pipeline.scenes import scenegen
    from pipeline.scenes.meshes import load_scene
    from pipeline.scenes.scenegen import SceneConfig

    ref = out / "reference.glb"
    scenegen.main(SceneConfig(seed=seed), ref)
    home = load_scene(ref)
    lo, hi = home.bounds
    rng = np.random.default_rng(seed)
    found = {"reference": (ref, {})}
    obj = out / "obj" / "home.obj"
    obj.parent.mkdir()
    cm = trimesh.Scene([_trimesh(p) for p in home.parts])
    cm.apply_transform(np.diag([100.0, 100.0, 100.0, 1.0]) @ np.linalg.inv(up_axis_to_z("y")))
    trimesh.exchange.export.export_scene(cm, obj)
    found["obj-cm-y-up"] = (obj, {"unit_scale": 0.01})
    careless = []
    for p in home.parts:
        f = p.faces[~(p.vertices[p.faces][:, :, 2].min(axis=1) > hi[2] - 0.35)]  # no ceilings
        if len(f):
            careless.append(_trimesh(p, f[:, ::-1] if rng.random() < 1 / 3 else f))
    found["careless"] = (_write_glb(careless, out / "careless.glb"), {})
    storeys = [_trimesh(p) for p in home.parts] + [_trimesh(p, dz=hi[2] - lo[2]) for p in home.parts]
    found["two-storeys"] = (_write_glb(storeys, out / "two_storeys.glb"), {})
    dense = subdivided(home, triangles)
    found["dense"] = (_write_glb([_trimesh(p) for p in dense.parts], out / "dense.glb"), {})
    ply = out / "vertex_colours.ply"
    ply.write_bytes(_vertex_coloured(dense).export(file_type="ply"))
    found["replica-like"] = (ply, {})
    return found


def _vertex_coloured(scene):
    """One z-up mesh whose colours are per vertex, sampled from the textures (as Replica's mesh.ply)."""
    import trimesh

    verts, faces, cols, off = [], [], [], 0
    for p in scene.parts:
        c = np.tile(np.asarray(p.base_color) * 255, (len(p.vertices), 1))
        if p.texture is not None and p.uv is not None:
            h, w = p.texture.shape[:2]
            x = np.clip((np.mod(p.uv[:, 0], 1.0) * w).astype(int), 0, w - 1)
            y = np.clip(((1 - np.mod(p.uv[:, 1], 1.0)) * h).astype(int), 0, h - 1)
            c = p.texture[y, x] * np.asarray(p.base_color)
        verts.append(p.vertices)
        faces.append(p.faces.astype(np.int64) + off)
        cols.append(np.column_stack([c, np.full(len(c), 255)]).astype(np.uint8))
        off += len(p.vertices)
    return trimesh.Trimesh(np.concatenate(verts), np.concatenate(faces), vertex_colors=np.concatenate(cols), process=False)


def map_one(name: str, path: str, load_kw: dict, points: int, seed: int, out: str) -> dict:
    import pycolmap

    from pipeline.errors import InputError, StageFailed
    from pipeline.maps import mapping
    from pipeline.maps.capture import CaptureConfig, mapping_points
    from pipeline.maps.mapping import MapConfig
    from pipeline.maps.sfm import SfMConfig
    from pipeline.scenes.freespace import FreeSpace
    from pipeline.scenes.meshes import load_scene

    pycolmap.logging.minloglevel = 2
    t = time.perf_counter()
    row = {
        "variant": name,
        "triangles": 0,
        "storeys": 0,
        "floor_m2": 0.0,
        "points": 0,
        "open_top": False,
        "turned": 0.0,
        "passed": False,
        "landmarks": 0,
        "reason": "",
    }
    try:
        scene = load_scene(path, **load_kw)
        space = FreeSpace(scene)
        row.update(triangles=scene.num_triangles, storeys=len(space.storeys()), open_top=space.open_top, turned=space.flipped_fraction)
        cfg = MapConfig(capture=CaptureConfig(points=points, seed=seed), sfm=SfMConfig(num_threads=1, seed=seed), unit_scale=load_kw.get("unit_scale", 1.0))
        area = space.floor_area()
        row.update(floor_m2=area, points=mapping_points(area, cfg.capture))
        mapping.main(path, Path(out) / name, cfg)
    except (InputError, StageFailed) as e:
        row["reason"] = str(e)[:120]
    summary = Path(out) / name / "summary.json"
    if summary.is_file():
        s = json.loads(summary.read_text())
        row.update(passed=bool(s["passed"]), landmarks=s["landmarks"], reason=row["reason"] or s.get("reason", ""))
    row["seconds"] = time.perf_counter() - t
    return row


@pytest.mark.slow
def test_a_home_written_the_ways_third_party_exports_come_maps_with_the_defaults_every_way(tmp_path, capsys):
    found = variants(3, 100_000, tmp_path)
    names = list(found)
    args = [names, [str(found[n][0]) for n in names], [found[n][1] for n in names], [24] * len(names), [3] * len(names)]
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as ex:
        rows = list(ex.map(map_one, *args, [str(tmp_path)] * len(names)))
    grid = []
    for r in rows:
        top = "yes" if r["open_top"] else "no"
        cells = (r["variant"], r["triangles"], r["storeys"], r["floor_m2"], r["points"], top, f"{100 * r['turned']:.0f} %", r["landmarks"], r["seconds"])
        grid.append((*cells, r["reason"] or "pass"))
    print_grid(grid, ("variant", "triangles", "storeys", "floor m2", "points", "open-top", "turned", "landmarks", "s", "gate"), digits=1)
    by = {r["variant"]: r for r in rows}
    assert names == ["reference", "obj-cm-y-up", "careless", "two-storeys", "dense", "replica-like"]
    assert [n for n, r in by.items() if not r["passed"]] == [], capsys.readouterr().out
    assert by["two-storeys"]["storeys"] == 2 and by["careless"]["open_top"] and by["careless"]["turned"] > 0.05
    assert by["dense"]["triangles"] >= 100_000 and by["reference"]["storeys"] == 1
