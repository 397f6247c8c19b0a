"""What makes ActLoc's inference fast must not change its answer: a waypoint's inputs made from its reach are those
made from the whole map, the z-buffer's disc spans are the plain disc, the traced network gives the eager logits, and
the observation lookups by landmark are the plain pass. And a grid finer than the readout's query cap shares queries."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import observations as O
from model.inputs import MapTracks, SampleConfig, WaypointTracks, inference_item, reach, visibility_input
from model.methods.methods import ActLocMethod
from model.train import TrainConfig, model_config

RECIPE_LIKE = dict(size="tiny", max_landmarks=48, max_cameras=8, visibility=True, reliability=True, tracks=True, matchable=True,
                   readout="cells", observation_bias=True)  # fmt: skip


def _map(n=30_000, m=60, seed=0):
    """A map larger than a waypoint's reach (landmarks in a 24 x 24 x 3 m block) with tracks of 1-5 cameras each."""
    rng = np.random.default_rng(seed)
    xyz = rng.uniform([0, 0, 0], [24, 24, 3], (n, 3)).astype(np.float32)
    rgb, err = rng.integers(0, 255, (n, 3)), rng.uniform(0, 0.6, n).astype(np.float32)
    center, q = rng.uniform([0, 0, 1.2], [24, 24, 2.0], (m, 3)), rng.normal(size=(m, 4))
    per = rng.integers(1, 6, n)
    obs = O.Observations(np.repeat(np.arange(n), per), rng.integers(0, m, int(per.sum())))
    return xyz, rgb, err, center, q, obs


WAYPOINTS = np.array([[12.0, 12.0, 1.2], [0.3, 23.5, 0.2], [6.0, 3.0, 2.9], [30.0, 30.0, 1.0]])  # the last off the map


def test_a_waypoints_inputs_from_its_reach_are_those_from_the_whole_map():
    xyz, rgb, err, center, q, obs = _map()
    cfg = TrainConfig(**RECIPE_LIKE)
    m = ActLocMethod(__import__("model.actloc", fromlist=["ActLoc"]).ActLoc(model_config(cfg, 6, 18)), cfg)
    tracks, track = MapTracks.of(xyz, obs), np.bincount(obs.landmark, minlength=len(xyz))
    s, everything = m.sample, np.arange(len(xyz))
    for x in WAYPOINTS:
        r = reach(xyz, x, s)
        assert len(r) < len(xyz) / 2 and np.all(np.diff(r) > 0)
        whole, near = WaypointTracks.at(xyz, center, tracks, x, everything), WaypointTracks.at(xyz, center, tracks, x, r)
        np.testing.assert_array_equal(near.visible, whole.visible)
        np.testing.assert_array_equal(near.grids(err, *m.view, s), whole.grids(err, *m.view, s))
        np.testing.assert_array_equal(visibility_input(xyz[r], err[r], x, *m.view, s), visibility_input(xyz, err, x, *m.view, s))
        # the tokens as the plain definition makes them: crop and cap over the whole map
        plain = inference_item(xyz, rgb, err, center, q, x, SampleConfig(**{**s.__dict__, "visibility": False, "matchable": False}),
                               np.random.default_rng([s.seed, 7]), track=track, tracks_of=whole.features)  # fmt: skip
        for shift in (0, 6):
            vis = visibility_input(xyz, err, x, *m.view, s)[None]
            got = m.batch(xyz, rgb, err, center, q, x[None], [7], track, shift, vis, tracks=tracks)
            ref = m.batch(xyz, rgb, err, center, q, x[None], [7], track, shift, vis, tracks=tracks, reaches=[everything])
            for key in ("landmarks", "cameras", "visibility", "matchable"):
                assert torch.equal(got[key], ref[key]), (x, shift, key)
            if shift == 0:
                assert torch.equal(got["landmarks"][0, : len(plain["landmarks"])], plain["landmarks"])
    off = reach(xyz, WAYPOINTS[-1], s)
    assert len(off) < 2000  # only the map's corner is within reach of a waypoint off it


def test_predict_makes_the_same_inputs_and_answer_on_one_core_and_two():
    """On two cores the visibility count runs beside the track inputs, and torch keeps to one thread meanwhile: the
    batch the network reads and its answer are those of one core, bit for bit, and torch's threads are given back."""
    xyz, rgb, err, center, q, obs = _map(seed=1)
    cfg = TrainConfig(**RECIPE_LIKE)
    from model.actloc import ActLoc

    m = ActLocMethod(ActLoc(model_config(cfg, 6, 18)), cfg)
    tracks, track = MapTracks.of(xyz, obs), np.bincount(obs.landmark, minlength=len(xyz))
    seen, answer = [], m._answer

    def recording(tokens, grids=None):
        made = {**tokens, **(grids() if grids else {})}
        seen.append(made)
        return answer(made)

    m._answer = recording
    threads = torch.get_num_threads()
    try:
        out = []
        for t in (1, 2):
            torch.set_num_threads(t)
            out.append(m.predict(xyz, rgb, err, center, q, WAYPOINTS, range(len(WAYPOINTS)), track, tracks=tracks))
            assert torch.get_num_threads() == t
    finally:
        torch.set_num_threads(threads)
    for key in ("landmarks", "landmark_mask", "cameras", "visibility", "matchable"):
        assert torch.equal(seen[0][key], seen[1][key]), key
    np.testing.assert_array_equal(out[0], out[1])


def _plain_splat(r0, c0, k, widen, d, rows, cols):
    """The z-buffer as its definition says: every (row, column) offset of each landmark's square, kept inside its disc."""
    zbuf = np.full(rows * cols, np.inf)
    for s in range(len(d)):
        kk = int(k[s])
        lim = max(kk, 0.5) ** 2
        for dr in range(-kk, kk + 1):
            rr = min(max(r0[s] + dr, 0), rows - 1)
            for dc in range(-kk, kk + 1):
                if dr * dr + dc * dc <= lim:
                    b = rr * cols + (c0[s] + int(np.rint(dc * widen[s]))) % cols
                    zbuf[b] = min(zbuf[b], d[s])
    return zbuf


@pytest.mark.parametrize("seed", range(4))
def test_the_z_buffers_disc_spans_are_the_plain_disc(seed):
    rng = np.random.default_rng(seed)
    rows, cols, n = 36, 72, 300
    r0, c0 = rng.integers(0, rows, n), np.r_[rng.integers(0, cols, n - 2), 0, cols - 1]  # discs across the seam
    k = rng.integers(0, 13, n)
    widen = 1.0 / np.maximum(np.cos(rng.uniform(-1.57, 1.57, n)), 0.05)  # up to 20: near the poles
    d = rng.uniform(0.1, 8.0, n)
    np.testing.assert_array_equal(O._splat(r0, c0, k, widen, d, rows, cols), _plain_splat(r0, c0, k, widen, d, rows, cols))


def test_observer_angles_of_some_landmarks_are_those_of_all_and_pairs_in_any_order_are_sorted():
    xyz, _, _, center, _, obs = _map(n=3000, seed=2)
    x = np.array([10.0, 10.0, 1.5])
    some = np.sort(np.random.default_rng(0).choice(len(xyz), 500, replace=False))
    full = O.observer_angles(xyz, center, obs, x, 2.0)
    np.testing.assert_array_equal(O.observer_angles(xyz, center, obs, x, 2.0, among=some), full[some])
    order = np.random.default_rng(1).permutation(len(obs.landmark))
    shuffled = O.Observations(obs.landmark[order], obs.camera[order])
    assert np.all(np.diff(shuffled.landmark) >= 0)
    np.testing.assert_array_equal(O.observer_angles(xyz, center, shuffled, x, 2.0), full)
    np.testing.assert_array_equal(shuffled.starts[-1], len(obs.landmark))


def test_the_traced_network_gives_the_eager_logits_and_an_empty_sample_takes_the_eager_model():
    from model.actloc import ActLoc

    cfg = TrainConfig(**RECIPE_LIKE)
    m = ActLocMethod(ActLoc(model_config(cfg, 6, 18)), cfg)
    xyz, rgb, err, center, q, obs = _map(seed=3)
    tracks, track = MapTracks.of(xyz, obs), np.bincount(obs.landmark, minlength=len(xyz))
    for ws in (WAYPOINTS[:1], WAYPOINTS[:3], WAYPOINTS):  # any batch size and token count, after tracing on the first
        b = m.batch(xyz, rgb, err, center, q, ws, range(len(ws)), track, tracks=tracks)
        m.trace = True
        traced = m.run(b)
        m.trace = False
        np.testing.assert_array_equal(traced, m.run(b))
        m.trace = True
    assert m._traced is not None  # traced once, on the first batch
    b = m.batch(xyz, rgb, err, center, q, WAYPOINTS[:2], [0, 1], track, tracks=tracks)
    b["landmark_mask"][1] = False  # a waypoint that sees no landmark
    out = m.run(b)
    assert np.isfinite(out).all()
    m.trace = False
    np.testing.assert_array_equal(out, m.run(b))


def test_the_token_streams_and_the_per_cell_head_apart_are_the_forward_pass():
    """Inference runs the token streams before the per-cell counts are done and adds the per-cell head's logits after:
    the sum is the model's forward pass, bit for bit."""
    from model.actloc import ActLoc

    cfg = TrainConfig(**RECIPE_LIKE)
    net = ActLoc(model_config(cfg, 6, 18)).eval()
    m = ActLocMethod(net, cfg)
    xyz, rgb, err, center, q, obs = _map(seed=4)
    tracks, track = MapTracks.of(xyz, obs), np.bincount(obs.landmark, minlength=len(xyz))
    vis = m.visibility(xyz, err, WAYPOINTS[:3])
    b = m.batch(xyz, rgb, err, center, q, WAYPOINTS[:3], [0, 1, 2], track, 6, vis, tracks=tracks)
    with torch.no_grad():
        assert torch.equal(net(b), net.token_logits(b) + net.grid_logits(b))
    tokens = m.batch(xyz, rgb, err, center, q, WAYPOINTS[:3], [0, 1, 2], track, 6, vis, tracks=tracks, grids=False)
    assert "visibility" not in tokens and "matchable" not in tokens
    per = m.waypoint_tracks(xyz, err, center, WAYPOINTS[:3], tracks)
    m.trace = False
    with torch.no_grad():
        eager = m.run(b)
    np.testing.assert_array_equal(m._answer(tokens, lambda: m.grid_inputs(6, vis, per)), eager)
    m.trace = True
    np.testing.assert_array_equal(m._answer(tokens, lambda: m.grid_inputs(6, vis, per)), eager)


def test_a_fine_grid_shares_the_readouts_queries_and_an_old_checkpoint_keeps_one_per_cell(tmp_path):
    from dataclasses import asdict

    from model import registry
    from model.actloc import QUERY_CELLS, ActLoc, ActLocConfig, query_grid

    assert query_grid(6, 18, QUERY_CELLS) == (6, 18) and query_grid(12, 36, QUERY_CELLS) == (6, 18) and query_grid(24, 72, QUERY_CELLS) == (6, 18)
    assert query_grid(7, 19, QUERY_CELLS) == (4, 10) and query_grid(24, 72, 0) == (24, 72)
    tiny = dict(dim=32, heads=4, ffn=64, self_layers=1, cross_layers=1, head_hidden=32, dropout=0.0, readout="cells")
    fine = ActLoc(ActLocConfig(rows=24, cols=72, **tiny)).eval()
    assert fine.readout.directions.shape[0] == 108 and fine.readout.parent.shape == (24 * 72,)
    assert set(fine.readout.parent.tolist()) == set(range(108))  # every query serves some cells
    g = torch.Generator().manual_seed(0)
    batch = {"landmarks": torch.randn(2, 30, 6, generator=g), "landmark_mask": torch.ones(2, 30, dtype=torch.bool),
             "cameras": torch.randn(2, 8, 7, generator=g), "camera_mask": torch.ones(2, 8, dtype=torch.bool)}  # fmt: skip
    with torch.no_grad():
        out = fine(batch)
    p = fine.readout.parent.view(24, 72)
    i, j = np.argwhere((p[:, :-1] == p[:, 1:]).numpy())[0]  # two neighbours that read one query
    assert out.shape == (2, 2, 24, 72) and not torch.equal(out[:, :, i, j], out[:, :, i, j + 1])  # each reads its own direction
    # a checkpoint saved before query_cells existed: one query per cell at its grid, as it was trained
    per_cell = ActLoc(ActLocConfig(rows=12, cols=36, query_cells=0, **tiny))
    mc = asdict(per_cell.cfg)
    del mc["query_cells"]
    torch.save({"model": per_cell.state_dict(), "model_config": mc, "train_config": {"size": "tiny", "readout": "cells"}}, tmp_path / "old.pt")
    loaded, _ = registry.load(tmp_path / "old.pt")
    assert loaded.readout.directions.shape[0] == 12 * 36 and not loaded.readout.shared


def test_a_forked_process_counts_on_its_own_threads():
    """A process forked after its parent used the worker pools (a Dask or Prefect process worker) gets pools of its
    own: the parent's, copied without their threads, would never run what it is given."""
    import multiprocessing as mp

    from model.methods import methods
    from pipeline.procs import thread_pool

    methods._pool().submit(int).result()
    thread_pool(2, "frustum").submit(int).result()  # the frustum counts' pool
    ctx = mp.get_context("fork")
    with ctx.Pool(1) as pool:
        got = pool.apply_async(_count_in_child).get(timeout=60)
    assert got == (0, 0)


def _count_in_child():
    from model.methods import methods
    from pipeline.procs import thread_pool

    return methods._pool().submit(int).result(timeout=30), thread_pool(2, "frustum").submit(int).result(timeout=30)
