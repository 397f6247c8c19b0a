"""Procedural scenes: deterministic, several connected rooms, and the texture mix that makes the problem real."""

import hashlib

import numpy as np

from pipeline.scenes import scenegen
from pipeline.scenes.freespace import WAYPOINTS, FreeSpace
from pipeline.scenes.meshes import load_scene
from pipeline.scenes.scenegen import SceneConfig, generate


def _sha(p):
    return hashlib.sha256(p.read_bytes()).hexdigest()


def test_same_seed_same_bytes_other_seed_other_scene(tmp_path):
    a = scenegen.main(SceneConfig(seed=7, rooms=2), tmp_path / "a.glb")
    b = scenegen.main(SceneConfig(seed=7, rooms=2), tmp_path / "b.glb")
    c = scenegen.main(SceneConfig(seed=8, rooms=2), tmp_path / "c.glb")
    assert _sha(tmp_path / "a.glb") == _sha(tmp_path / "b.glb")
    assert _sha(tmp_path / "a.glb") != _sha(tmp_path / "c.glb")
    assert a.room_rects == b.room_rects and a.room_rects != c.room_rects


def test_glb_is_y_up_and_loads_z_up(procedural_scene):
    import trimesh

    raw = trimesh.load(procedural_scene, force="scene")
    ext = raw.bounds[1] - raw.bounds[0]
    assert 2.5 < ext[1] < 3.1  # glTF y is up: the storey height
    scene = load_scene(procedural_scene)
    lo, hi = scene.bounds
    assert abs(lo[2] + 0.05) < 1e-3 and 2.6 < hi[2] < 3.0  # floor slab below z=0, ceiling slab on top


def test_each_room_has_free_space(procedural_scene):
    import json

    info = json.loads(procedural_scene.with_suffix(".json").read_text())
    assert info["rooms"] == 4
    fs = FreeSpace(load_scene(procedural_scene))
    pts = fs.sample(300, WAYPOINTS, seed=1)
    for x0, y0, x1, y1 in info["room_rects"]:
        inside = (pts[:, 0] > x0) & (pts[:, 0] < x1) & (pts[:, 1] > y0) & (pts[:, 1] < y1)
        assert inside.sum() >= 10  # (that the rooms are joined: test_every_room_and_the_corridor_reachable_from_the_first)


def test_texture_mix_textureless_and_feature_rich(procedural_scene):
    scene = load_scene(procedural_scene)
    area = lambda p: float(np.sum(np.linalg.norm(np.cross(*(p.vertices[p.faces[:, k]] - p.vertices[p.faces[:, 0]] for k in (1, 2))), axis=1)) / 2)  # noqa: E731
    flat = sum(area(p) for p in scene.parts if p.texture is None)
    textured = sum(area(p) for p in scene.parts if p.texture is not None)
    assert 0.25 < flat / (flat + textured) < 0.8  # ceilings, upper walls, some plain walls
    # feature-rich textures really are: gradient energy of book/poster textures >> flat paint (zero)
    grads = [np.abs(np.diff(p.texture.astype(float), axis=1)).mean() for p in scene.parts if p.texture is not None]
    assert max(grads) > 10 and min(grads) < max(grads) / 3  # some weak textures (plaster, carpet), some strong


def test_rooms_parameter(tmp_path):
    for n in (1, 3, 6):
        info = scenegen.main(SceneConfig(seed=3, rooms=n), tmp_path / f"r{n}.glb")
        rooms = [k for k in info.room_kinds if k != "corridor"]
        assert info.rooms == n == len(rooms) and len(info.room_rects) == len(info.room_kinds) and info.triangles > 100
        assert ("corridor" in info.room_kinds) == (n >= 3) and (info.room_kinds.count("plain") == (n >= 3))


def _reachable_rooms(path, info) -> list[bool]:
    """Flood fill over a 10 cm grid at 1 m height, through cells >= 0.2 m from any surface, from the first room."""
    from collections import deque

    fs = FreeSpace(load_scene(path))
    rects = np.array(info.room_rects)
    xs = np.arange(rects[:, 0].min(), rects[:, 2].max(), 0.1)
    ys = np.arange(rects[:, 1].min(), rects[:, 3].max(), 0.1)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    free = (fs.clearance(np.column_stack([X.ravel(), Y.ravel(), np.ones(X.size)])) >= 0.2).reshape(X.shape)
    x0, y0, x1, y1 = rects[0]
    start = np.argwhere(free & (X > x0) & (X < x1) & (Y > y0) & (Y < y1))[0]
    seen = np.zeros_like(free)
    seen[tuple(start)] = True
    q = deque([tuple(start)])
    while q:
        i, j = q.popleft()
        for a, b in ((i + 1, j), (i - 1, j), (i, j + 1), (i, j - 1)):
            if 0 <= a < free.shape[0] and 0 <= b < free.shape[1] and free[a, b] and not seen[a, b]:
                seen[a, b] = True
                q.append((a, b))
    return [bool((seen & (X > r[0]) & (X < r[2]) & (Y > r[1]) & (Y < r[3])).any()) for r in rects]


def test_every_room_and_the_corridor_reachable_from_the_first(tmp_path):
    for seed, rooms in ((0, 4), (5, 3), (2, 6)):
        info = scenegen.main(SceneConfig(seed=seed, rooms=rooms), tmp_path / f"s{seed}.glb")
        assert all(_reachable_rooms(tmp_path / f"s{seed}.glb", info)), (seed, info.room_kinds)


def test_walls_enclose_rooms_a_sealed_room_is_unreachable(tmp_path):
    # the flood fill can fail: with no doors (one room per scene, its outside unreachable) nothing leaks out of the shell
    info = scenegen.main(SceneConfig(seed=1, rooms=1), tmp_path / "one.glb")
    outside = [[info.room_rects[0][2] + 0.3, info.room_rects[0][1], info.room_rects[0][2] + 2.0, info.room_rects[0][3]]]
    info.room_rects = info.room_rects + outside
    assert _reachable_rooms(tmp_path / "one.glb", info) == [True, False]


def test_hard_zones_plain_room_repeated_tile_and_tiled_walls():
    scene, info = generate(SceneConfig(seed=4, rooms=4))
    names = set(scene.geometry)
    assert "wall_tile" in names and info.room_kinds.count("plain") == 1 and info.room_kinds.count("corridor") >= 2
    tiled, tinfo = generate(SceneConfig(seed=4, rooms=4, tiled_walls=True))
    assert not any(n.startswith("wall_") and n != "wall_tile" for n in tiled.geometry)  # every textured wall is the tile
    uv = tiled.geometry["wall_tile"].visual.uv
    assert uv.max() - uv.min() > 5  # metric UVs: the tile repeats across each wall


def test_every_box_face_reads_unmirrored_from_outside():
    """Seen from outside a face, a texture's u runs right and v up: (grad u, grad v, outward normal) is right-handed
    (a poster reads as drawn, not mirrored)."""
    b = scenegen._Builder()
    for name, fit in (("fit", True), ("metric", False)):
        b.material(name, tile_m=0.5)
        b.box(name, (0.0, 0.0, 0.0), (1.0, 0.5, 2.0), scenegen._rot_z(30.0), (3.0, 1.0, 0.0), uv_fit=fit)
        V, UV, F = b.chunks[name][0]
        for f in F:
            p, uv = V[f], UV[f]
            E, D = np.stack([p[1] - p[0], p[2] - p[0]]), np.stack([uv[1] - uv[0], uv[2] - uv[0]])
            grad = E.T @ np.linalg.solve(E @ E.T, D)  # columns: the gradients of u and v in the face's plane
            outward = np.cross(E[0], E[1])  # faces are wound counter-clockwise seen from outside
            assert np.cross(grad[:, 0], grad[:, 1]) @ outward > 0, (name, outward)
