"""The map's tracks: read from real COLMAP models and shards, restricted to a sparsity level, and what `matchable`
counts from them on cases whose answer is known by construction."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from model import observations as O
from model.methods.methods import MapLevel, Matchable, MaxVisibility
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics, in_view

K = Intrinsics()


def _level(xyz, centers, pairs, waypoint, grid=Grid(6, 18)) -> MapLevel:
    xyz, centers = np.asarray(xyz, np.float32), np.asarray(centers, np.float64)
    n, h, w = len(xyz), grid.rows, grid.cols
    obs = O.Observations(np.array([p[0] for p in pairs], np.int64), np.array([p[1] for p in pairs], np.int64))
    return MapLevel("synthetic", 0, xyz, np.zeros((n, 3), np.uint8), np.zeros(n, np.float32), centers, np.tile([1.0, 0, 0, 0], (len(centers), 1)),
                    np.array([waypoint], np.float64), np.zeros((1, h, w)), np.zeros((1, h, w)), grid, K, obs=obs)  # fmt: skip


def _facing_x(grid: Grid) -> tuple[int, int]:
    """The cell looking along +x, level."""
    cells = grid.cells()
    k = min(range(len(cells)), key=lambda c: abs(((cells[c][2] + 180) % 360) - 180) + abs(cells[c][3]))
    return int(cells[k][0]), int(cells[k][1])


def test_a_landmark_seen_only_from_behind_or_from_far_is_not_matchable():
    x = np.array([0.0, 0.0, 1.5])
    xyz = [[3.0, 0.0, 1.5], [3.0, 0.2, 1.5], [3.0, -0.2, 1.5]]
    # 0: seen by a camera behind the query (same side, 4 m away: the query's ray within 0 deg, 3/4 the distance)
    # 1: seen only from the far side of the landmark (the reverse ray, 180 deg); 2: seen from the query's side at 20x
    centers = [[-1.0, 0.0, 1.5], [6.0, 0.2, 1.5], [-57.0, 3.8, 1.5]]
    L = _level(xyz, centers, [(0, 0), (1, 1), (2, 2)], x)
    obs = L.observations("test")
    ang = O.observer_angles(L.xyz, L.center, obs, x)
    assert ang[0] == pytest.approx(0.0, abs=1e-3) and ang[1] > 170.0 and ang[2] < 1.0
    assert O.seen_like(L.xyz, L.center, obs, x).tolist() == [True, False, False]  # 2 fails the distance ratio
    assert O.seen_like(L.xyz, L.center, obs, x, max_ratio=30.0).tolist() == [True, False, True]
    i, j = _facing_x(L.grid)
    assert MaxVisibility().score(L, 0)["max_visibility"][i, j] == 3
    m = Matchable(max_angle_deg=30.0, max_ratio=2.0, occlusion=()).score(L, 0)["matchable"]
    assert int(m[i, j]) == 1 and m.max() < 2  # only landmark 0, the plain count only breaking ties
    assert Matchable(max_ratio=1.25).score(L, 0)["matchable"].max() < 1  # 0 was seen from 4/3 the distance: past 1.25x


def test_a_landmark_behind_a_wall_of_the_maps_own_landmarks_is_hidden():
    x = np.array([0.0, 0.0, 1.5])
    yy, zz = np.meshgrid(np.arange(-0.5, 0.51, 0.05), np.arange(1.0, 2.01, 0.05))
    wall = np.column_stack([np.full(yy.size, 2.0), yy.ravel(), zz.ravel()])  # a 1 m x 1 m textured wall 2 m ahead
    behind = [[4.0, 0.1, 1.6], [4.0, 3.0, 1.5]]  # one straight behind the wall, one off to its side
    xyz = np.vstack([wall, behind])
    vis = O.unoccluded(xyz, x, O.footprints(xyz))
    assert vis[: len(wall)].mean() > 0.98  # the wall sees itself
    assert vis[-2:].tolist() == [False, True]
    cams = [[-1.0, 0.0, 1.5]]  # one map camera saw all of it, from behind the query
    L = _level(xyz, cams, [(k, 0) for k in range(len(xyz))], x)
    i, j = _facing_x(L.grid)
    seen = int(Matchable(max_ratio=2.0, occlusion=()).score(L, 0)["matchable"][i, j])
    hidden = int(Matchable(max_ratio=2.0, occlusion=("zbuffer",)).score(L, 0)["matchable"][i, j])
    assert seen - hidden >= 1 and hidden >= 0.98 * len(wall)


def test_a_landmark_behind_a_plain_wall_the_map_never_saw_through_is_blocked():
    """Two rooms split by a wall at x = 3 that holds no landmark (no z-buffer can see it): the map's cameras in each
    room saw only their own room, so the space they carved stops at the wall."""
    rng = np.random.default_rng(0)
    a = np.column_stack([rng.uniform(0.0, 2.8, 400), np.full(400, 2.0), rng.uniform(0.5, 2.5, 400)])  # room A's side wall
    b = np.column_stack([np.full(400, 6.0), rng.uniform(-1.8, 1.8, 400), rng.uniform(0.5, 2.5, 400)])  # room B's far wall
    cams_a = [[cx, cy, 1.5] for cx in (0.5, 1.0, 1.5, 2.0, 2.5) for cy in (-1.5, -0.5, 0.5)]
    cams_b = [[cx, cy, 1.5] for cx in (4.0, 4.5, 5.0) for cy in (-1.0, 0.0, 1.0)]
    xyz, centers = np.vstack([a, b]), np.array(cams_a + cams_b, np.float64)
    pairs = [(k, c) for k in range(400) for c in range(len(cams_a))] + [(400 + k, len(cams_a) + c) for k in range(400) for c in range(len(cams_b))]
    obs = O.Observations(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
    carved = O.carve(xyz, centers, obs)
    vis = O.unblocked(xyz, np.array([1.0, 0.0, 1.5]), carved)
    assert vis[:400].mean() > 0.9 and vis[400:].mean() < 0.05
    vis_b = O.unblocked(xyz, np.array([4.5, 0.5, 1.5]), carved)  # from room B it is the other way round
    assert vis_b[400:].mean() > 0.9 and vis_b[:400].mean() < 0.05
    assert O.unoccluded(xyz, np.array([1.0, 0.0, 1.5]), O.footprints(xyz))[400:].mean() > 0.5  # what the z-buffer alone misses


def test_a_map_without_tracks_is_refused_by_name():
    L = _level([[3.0, 0, 1.5]], [[0.0, 0, 1.5]], [], [0.0, 0.0, 1.5])
    L.obs = None
    with pytest.raises(InputError, match="has no tracks.*matchable"):
        Matchable().score(L, 0)


def test_tracks_of_a_built_map_name_cameras_that_see_their_landmarks(small_map):
    from pipeline.maps.map_files import load_cameras, load_landmarks
    from pipeline.maps.observations import read_observations

    map_dir = small_map[0]
    lm, cams = load_landmarks(map_dir), load_cameras(map_dir)
    li, ci = read_observations(map_dir / "colmap", lm["point3D_id"], cams["name"])
    assert np.all(np.diff(li) >= 0) and len(li) > len(lm["xyz"])
    per = np.bincount(li, minlength=len(lm["xyz"]))  # distinct observing cameras: a track may hold one image twice
    assert np.all((per >= 1) & (per <= lm["track_len"])) and (per == lm["track_len"]).mean() > 0.9
    from pipeline.geometry import rotation_from_quat

    for e in np.random.default_rng(0).choice(len(li), 300, replace=False):  # each observer sees its landmark
        R, t = rotation_from_quat(cams["qvec"][ci[e]]), cams["tvec"][ci[e]]
        assert in_view((lm["xyz"][li[e]] @ R.T + t)[None], K, max_range=50.0)[0]
    # by registered name when no names are given: the order of cameras.npz
    li2, ci2 = read_observations(map_dir / "colmap", lm["point3D_id"])
    np.testing.assert_array_equal(li, li2) and np.testing.assert_array_equal(ci, ci2)
    with pytest.raises(InputError, match="lacks 1 of"):
        read_observations(map_dir / "colmap", np.append(lm["point3D_id"], 10**9))


def test_a_shards_tracks_at_a_sparsity_level_are_the_levels_own_model(small_version, small_labels, tmp_path):
    import pycolmap

    from model.methods.methods import shared_map, split_levels
    from pipeline.maps.map_files import load_cameras, load_landmarks
    from pipeline.maps.observations import read_observations, registered_names
    from storage.reader import ShardArrays
    from storage.versions import load_version, shard_dirs

    root, name = small_version
    man = load_version(root, name)
    shard = shard_dirs(root, man, "train")[0]
    a = ShardArrays(shard)
    for L in split_levels(root, man, "train", (50,)):
        if L.scene_id != a.scene_id:
            continue
        got = L.observations("test")
        li_f, ci = shared_map(a, 50)  # the level's landmarks (below the error filter) and cameras, as shard indices
        pid = {int(p): k for k, p in enumerate(a._group["landmarks/point3D_id"][:][li_f])}
        shard_names = registered_names(pycolmap.Reconstruction(str(shard / "colmap")))
        cam = {shard_names[c]: k for k, c in enumerate(ci)}
        sub = small_labels / "maps" / "sparsity-50"  # the level's own model, as sparsify wrote it
        lm, cams = load_landmarks(sub), load_cameras(sub)
        li, cj = read_observations(sub / "colmap", lm["point3D_id"], cams["name"])
        want = {(pid[int(lm["point3D_id"][i])], cam[str(cams["name"][c])]) for i, c in zip(li, cj, strict=True) if int(lm["point3D_id"][i]) in pid}
        assert set(zip(got.landmark.tolist(), got.camera.tolist(), strict=True)) == want
        m, v = Matchable().score(L, 0)["matchable"], MaxVisibility().score(L, 0)["max_visibility"]
        assert np.all(np.floor(m) <= v) and (np.floor(m) < v).any()
        break
    else:
        pytest.fail("no train shard at level 50")
    # a damaged model is refused, never read
    bad = tmp_path / "shard"
    shutil.copytree(shard, bad)
    f = next((bad / "colmap").glob("points3D.*"))
    f.write_bytes(f.read_bytes()[:-7])
    with pytest.raises(InputError, match="damaged: colmap/points3D"):
        _ = ShardArrays(bad).observations


def test_predict_with_matchable_reads_the_tracks_of_a_users_colmap_model(small_map, tmp_path):
    """`actloc predict --method matchable` on a COLMAP model (imported, its tracks read from the model's folder) equals
    it on the built map; a map folder whose model is gone is refused by name."""
    import json

    from pipeline.maps.colmap_import import import_colmap

    from .test_inputs import cli

    wp = tmp_path / "wp.txt"
    np.savetxt(wp, [[1.0, 1.0, 1.2], [2.0, 1.5, 0.8]])
    runs = {}
    for name, src in (("map", ["--map", str(small_map[0])]), ("colmap", ["--colmap", str(small_map[0] / "colmap")])):
        code, out, err = cli(["predict", "--method", "matchable", *src, "--waypoints", str(wp), "--out", str(tmp_path / name), "--no-png", "--json"])
        assert code == 0, err[-2000:]
        runs[name] = np.load(tmp_path / name / "locmaps.npy")
        assert json.loads(out.strip().splitlines()[-1])["method"] == "matchable"
    np.testing.assert_allclose(runs["colmap"], runs["map"], atol=1e-5)
    code, out, _ = cli(
        ["predict", "--method", "max_visibility", "--map", str(small_map[0]), "--waypoints", str(wp), "--out", str(tmp_path / "mv"), "--no-png", "--json"]
    )
    assert (np.floor(runs["map"]) <= np.load(tmp_path / "mv" / "locmaps.npy")).all()
    shutil.copytree(small_map[0] / "colmap", tmp_path / "model")
    import_colmap(tmp_path / "model", tmp_path / "imported")
    shutil.rmtree(tmp_path / "model")  # the user's model moved away after the import
    code, _, err = cli(["predict", "--method", "matchable", "--map", str(tmp_path / "imported"), "--waypoints", str(wp), "--out", str(tmp_path / "gone")])
    assert code == 2 and "tracks" in err and "not on this machine" in err and "Traceback" not in err
