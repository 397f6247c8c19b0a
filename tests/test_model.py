"""The ActLoc network: shapes, invariances the architecture promises, preprocessing, a tiny overfit, checkpoints."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model.actloc import ActLoc, ActLocConfig, masked_mean
from model.inputs import SampleConfig, model_inputs

TINY = dict(dim=32, heads=4, ffn=64, self_layers=1, cross_layers=1, head_hidden=32, dropout=0.0)


def _inputs(lm, lmm, cam, camm) -> dict:
    return {"landmarks": lm, "landmark_mask": lmm, "cameras": cam, "camera_mask": camm}


def _batch(b=3, n=40, m=12, seed=0, pad_lm=0, pad_cam=0):
    g = torch.Generator().manual_seed(seed)
    lm, cam = torch.randn(b, n + pad_lm, 6, generator=g), torch.randn(b, m + pad_cam, 7, generator=g)
    lm_mask = torch.zeros(b, n + pad_lm, dtype=torch.bool)
    lm_mask[:, :n] = True
    cam_mask = torch.zeros(b, m + pad_cam, dtype=torch.bool)
    cam_mask[:, :m] = True
    return lm, lm_mask, cam, cam_mask


@pytest.mark.parametrize("readout", ["mean", "cells"])
@pytest.mark.parametrize("variant", ["full", "cameras", "landmarks"])
@pytest.mark.parametrize("grid", [(6, 18), (12, 36), (24, 72)])
@pytest.mark.parametrize("classes", [2, 4])
def test_output_shape_for_every_variant_and_grid(variant, grid, classes, readout):
    m = ActLoc(ActLocConfig(rows=grid[0], cols=grid[1], classes=classes, variant=variant, readout=readout, **TINY)).eval()
    out = m(_inputs(*_batch()))
    assert out.shape == (3, classes, *grid) and torch.isfinite(out).all()


@pytest.mark.parametrize("readout", ["mean", "cells"])
@pytest.mark.parametrize("variant", ["full", "cameras", "landmarks"])
def test_padding_changes_nothing(variant, readout):
    m = ActLoc(ActLocConfig(variant=variant, readout=readout, **TINY)).eval()
    lm, lmm, cam, camm = _batch()
    ref = m(_inputs(lm, lmm, cam, camm))
    lm2, lmm2, cam2, camm2 = _batch(pad_lm=17, pad_cam=5)
    lm2[:, :40], cam2[:, :12] = lm, cam
    lm2[:, 40:] = 1e3 * torch.randn_like(lm2[:, 40:])  # garbage in the padded slots
    torch.testing.assert_close(m(_inputs(lm2, lmm2, cam2, camm2)), ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("readout", ["mean", "cells"])
def test_token_order_changes_nothing(readout):
    m = ActLoc(ActLocConfig(readout=readout, **TINY)).eval()
    lm, lmm, cam, camm = _batch()
    ref = m(_inputs(lm, lmm, cam, camm))
    out = m(_inputs(lm[:, torch.randperm(40)], lmm, cam[:, torch.randperm(12)], camm))
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-5)


def test_a_sample_without_landmarks_is_finite_and_mean_pool_ignores_padding():
    m = ActLoc(ActLocConfig(**TINY)).eval()
    lm, lmm, cam, camm = _batch()
    lmm[1] = False
    assert torch.isfinite(m(_inputs(lm, lmm, cam, camm))).all()
    x = torch.tensor([[[1.0], [3.0], [100.0]]])
    assert masked_mean(x, torch.tensor([[True, True, False]])).item() == 2.0


def test_shifting_scene_and_waypoint_together_changes_nothing():
    rng = np.random.default_rng(0)
    xyz, rgb, err = rng.uniform(-6, 6, (500, 3)), rng.integers(0, 255, (500, 3)), rng.uniform(0, 1, 500)
    center, q = rng.uniform(-6, 6, (30, 3)), rng.normal(size=(30, 4))
    x, shift = np.array([0.5, -1.0, 1.2]), np.array([103.0, -55.5, 7.25])
    a = model_inputs(xyz, rgb, err, center, q, x)
    b = model_inputs(xyz + shift, rgb, err, center + shift, q, x + shift)
    for u, v in zip(a, b, strict=True):
        np.testing.assert_allclose(u, v, atol=2e-4)
    m = ActLoc(ActLocConfig(**TINY)).eval()

    def run(lm, cam):
        ones = lambda k: torch.ones(1, k, dtype=torch.bool)  # noqa: E731
        return m(_inputs(torch.from_numpy(lm)[None], ones(len(lm)), torch.from_numpy(cam)[None], ones(len(cam))))

    torch.testing.assert_close(run(*a), run(*b), rtol=1e-4, atol=1e-4)


def test_crop_and_error_filter():
    xyz = np.array([[0, 0, 0], [3.9, -3.9, 1.9], [4.1, 0, 0], [0, 0, 2.1], [1, 1, 1]], np.float32)
    err = np.array([0.1, 0.4, 0.1, 0.1, 0.6])
    rgb = np.full((5, 3), 255)
    lm, cams = model_inputs(xyz + 10, rgb, err, np.zeros((2, 3)), np.tile([1.0, 0, 0, 0], (2, 1)), np.array([10.0, 10.0, 10.0]))
    np.testing.assert_allclose(lm[:, :3], xyz[[0, 1]], atol=1e-5)  # outside the 8x8x4 m box and err >= 0.5 px are dropped
    np.testing.assert_allclose(lm[:, 3:], 1.0)
    np.testing.assert_allclose(cams[:, :3], -10.0)
    for how in ("voxel", "random"):
        capped, _ = model_inputs(xyz, rgb, np.zeros(5), np.zeros((1, 3)), np.ones((1, 4)), np.zeros(3), SampleConfig(max_landmarks=2, subsample=how))
        assert 1 <= len(capped) <= 2


def test_camera_cap_keeps_the_nearest_cameras():
    centres = np.array([[9.0, 0, 0], [1.0, 0, 0], [0, -3.0, 0], [0, 0, 0.5], [20.0, 0, 0]])
    q = np.tile([1.0, 0, 0, 0], (5, 1))
    _, cams = model_inputs(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), centres, q, np.zeros(3), SampleConfig(max_cameras=3))
    np.testing.assert_allclose(cams[:, :3], centres[[1, 2, 3]])  # the 3 nearest, in map order
    _, every = model_inputs(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), centres, q, np.zeros(3), SampleConfig(max_cameras=None))
    assert len(every) == 5


def test_voxel_cap_spreads_landmarks_over_space():
    from model.inputs import voxel_subsample

    rng = np.random.default_rng(0)
    dense = rng.normal([0, 0, 0], 0.05, (5000, 3))  # a dense blob (a textured poster) ...
    sparse = rng.uniform(-4, 4, (200, 3))  # ... and landmarks spread over the room
    xyz = np.concatenate([dense, sparse])
    idx = voxel_subsample(xyz, 300, np.random.default_rng(1))
    assert len(idx) <= 300 and len(np.unique(idx)) == len(idx)
    assert (idx >= 5000).sum() > 100, "a random subset would keep ~11 of the 200 spread landmarks"
    np.testing.assert_array_equal(voxel_subsample(xyz, 300, np.random.default_rng(1)), idx)


def _voxel_reference(xyz, cap, rng, start_m=0.05, grow=1.25):
    """The voxel subsample as first written: one np.unique per voxel size, from start_m up, until cap voxels fit."""
    perm = rng.permutation(len(xyz))
    p, size = xyz[perm] - xyz.min(axis=0), start_m
    while True:
        k = np.floor(p / size).astype(np.int64)
        _, first, counts = np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2], return_index=True, return_counts=True)
        if len(first) <= cap:
            order = np.argsort(perm[first])
            return perm[first][order], counts[order]
        size *= grow


def test_voxel_subsample_and_crop_are_the_plain_definitions():
    """The compiled subsample (stops counting at cap + 1 voxels) keeps the landmarks and counts of one np.unique per
    voxel size, in float32 and float64; the one-pass crop keeps what the float32 box and error filter keep."""
    from model.inputs import _crop, voxel_subsample_counts

    rng = np.random.default_rng(4)
    for trial in range(12):
        dt = (np.float32, np.float64)[trial % 2]
        xyz = rng.normal(0, rng.uniform(0.3, 3), (int(rng.integers(300, 6000)), 3)).astype(dt)
        if trial % 3 == 0:
            xyz = np.concatenate([xyz, rng.normal(1, 0.02, (2000, 3)).astype(dt)])  # a dense poster
        cap = int(rng.choice([16, 128, 300]))
        got, want = voxel_subsample_counts(xyz, cap, np.random.default_rng(trial)), _voxel_reference(xyz, cap, np.random.default_rng(trial))
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        err = rng.uniform(0, 1, len(xyz)).astype(dt)
        err[::7] = np.nan
        x, half = rng.uniform(-1, 1, 3), np.array([2.0, 1.5, 0.7], np.float32)
        d = np.asarray(xyz, np.float32) - np.asarray(x, np.float32)
        want_idx = np.flatnonzero((err < 0.3) & np.all(np.abs(d) <= half, axis=1))
        np.testing.assert_array_equal(_crop(xyz, err, x, half, 0.3), want_idx)


def test_density_feature_says_how_many_landmarks_each_kept_one_stands_for():
    """Capped at 300, a 5000-landmark poster and 200 spread landmarks look alike to the model unless each kept landmark
    says how many it stands for: the counts add up to the crop, and the poster's are the large ones."""
    from model.inputs import voxel_subsample, voxel_subsample_counts

    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.normal([1, 0, 0], 0.05, (5000, 3)), rng.uniform(-3, 3, (200, 3))])
    idx, counts = voxel_subsample_counts(xyz, 300, np.random.default_rng(1))
    np.testing.assert_array_equal(idx, voxel_subsample(xyz, 300, np.random.default_rng(1)))
    assert counts.sum() == len(xyz) and counts[idx < 5000].mean() > 20 * counts[idx >= 5000].mean()
    rgb, err, cams = np.zeros((len(xyz), 3)), np.zeros(len(xyz)), (np.zeros((1, 3)), np.tile([1.0, 0, 0, 0], (1, 1)))
    plain, _ = model_inputs(xyz, rgb, err, *cams, np.zeros(3), SampleConfig(max_landmarks=300))
    dense, _ = model_inputs(xyz, rgb, err, *cams, np.zeros(3), SampleConfig(max_landmarks=300, density=True))
    assert plain.shape[1] == 6 and dense.shape == (len(plain), 7)
    np.testing.assert_array_equal(dense[:, :6], plain)
    assert dense[:, 6].max() > 0.4 and dense[:, 6].min() == 0.0  # log2(count) / 8: a voxel of one landmark is 0
    uncapped, _ = model_inputs(xyz[:50], rgb[:50], err[:50], *cams, np.zeros(3), SampleConfig(max_landmarks=300, density=True))
    assert np.all(uncapped[:, 6] == 0.0)


# the pooled readout learns two waypoints in a few steps; the cell readout's attention needs more, at a lower rate
@pytest.mark.parametrize(("readout", "steps", "lr"), [("mean", 80, 3e-3), ("cells", 400, 1e-3)])
def test_tiny_model_overfits_a_tiny_batch(readout, steps, lr):
    torch.manual_seed(0)
    m = ActLoc(ActLocConfig(rows=6, cols=18, readout=readout, **{**TINY, "dim": 32, "ffn": 64}))
    lm, lmm, cam, camm = _batch(b=2, n=30, m=8, seed=1)
    y = (torch.rand(2, 6, 18, generator=torch.Generator().manual_seed(2)) > 0.4).long()
    # a decaying rate: at a constant rate the cell readout's attention oscillates (by thread count)
    opt = torch.optim.AdamW(m.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    for _ in range(steps):
        loss = torch.nn.functional.cross_entropy(m(_inputs(lm, lmm, cam, camm)), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    m.eval()
    acc = (m(_inputs(lm, lmm, cam, camm)).argmax(1) == y).float().mean().item()
    assert acc >= 0.95, acc


def test_visibility_head_turns_with_the_map_and_changes_the_cells_it_sees():
    """Circular along yaw: the visibility grid rolled by k columns rolls the head's logits by k; a count added in one
    cell moves that cell's logits (and its neighbours'), not a cell far away."""
    torch.manual_seed(0)
    m = ActLoc(ActLocConfig(**TINY, visibility=True)).eval()
    lm, lmm, cam, camm = _batch(b=2)
    vis = torch.rand(2, 6, 18)
    base = _inputs(lm, lmm, cam, camm)
    with torch.no_grad():
        a = m(base | {"visibility": vis})
        b = m(base | {"visibility": torch.roll(vis, 5, dims=2)})
        head = a - m.visibility(vis[:, None])  # the token streams' part, the same for both
        torch.testing.assert_close(b - head, torch.roll(a - head, 5, dims=3))
        bumped = vis.clone()
        bumped[:, 3, 9] += 1.0
        c = m(base | {"visibility": bumped})
    moved = (c - a).abs().amax(dim=(0, 1))
    assert moved[3, 9] > 0 and moved[3, 0] == 0 and moved[0, 9] == 0


def test_visibility_input_counts_the_frustum_and_turns_with_the_map():
    from model.inputs import rotate_map, visibility_input
    from pipeline.frustum import frustum_counts
    from pipeline.geometry import Grid, Intrinsics, pose_from_view

    rng = np.random.default_rng(3)
    K, grid = Intrinsics(), Grid()
    xyz, x = rng.uniform(-5, 5, (3000, 3)), np.array([0.3, -0.2, 1.1])
    from model.methods.baselines import project

    wide = Intrinsics.from_fov(400, 240, 100.0)
    for g, cam in ((grid, K), (Grid(12, 36), K), (Grid(4, 7), K), (grid, wide)):
        slow = np.zeros((g.rows, g.cols))
        for i, j, yaw, pitch in g.cells():  # one projection per cell, the definition
            R, t = pose_from_view(x, yaw, pitch)
            pc = xyz @ R.T + t
            z = np.where(pc[:, 2] > 0.1, pc[:, 2], 1.0)
            u, v = cam.fx * pc[:, 0] / z + cam.cx, cam.fy * pc[:, 1] / z + cam.cy
            ok = (pc[:, 2] > 0.1) & (np.linalg.norm(pc, axis=1) <= 8.0) & (u >= -0.5) & (u < cam.width - 0.5) & (v >= -0.5) & (v < cam.height - 0.5)
            slow[i, j] = ok.sum()
        np.testing.assert_array_equal(frustum_counts(xyz, x, g, cam), slow)  # exact: the one visibility rule
        seen_by_lwl = np.array([[len(project(xyz, x, yaw, pitch, cam).uv) for _, _, yaw, pitch in g.cells()]]).reshape(g.rows, g.cols)
        np.testing.assert_array_equal(seen_by_lwl, slow)  # FIF and LWL see exactly what max-visibility counts
    assert frustum_counts(xyz[:0], x, grid, K).sum() == 0
    err = np.where(rng.random(len(xyz)) < 0.3, 2.0, 0.1)  # 30 % fail the 0.5 px filter and are not counted
    vis = visibility_input(xyz, err, x, grid, K)
    np.testing.assert_allclose(vis, np.log1p(frustum_counts(xyz[err < 0.5], x, grid, K)) / 8.0, rtol=1e-6)
    turned, _, _ = rotate_map(xyz, np.zeros((0, 3)), np.zeros((0, 4)), x, 3 * 20.0)  # 3 columns of 20 deg
    np.testing.assert_allclose(visibility_input(turned, err, x, grid, K), np.roll(vis, 3, axis=1), atol=0.02)


def test_the_cell_readout_queries_each_cell_by_its_viewing_direction():
    """Cell (i, j)'s query is its direction: the same yaw and pitch as pipeline.geometry.Grid's cell (i, j)."""
    from model.actloc import cell_directions
    from pipeline.geometry import Grid

    d = cell_directions(6, 18).reshape(6, 18, 4).numpy()
    g = Grid(6, 18)
    yaw, pitch = np.degrees(np.arctan2(d[..., 1], d[..., 0])), np.degrees(np.arctan2(d[..., 3], d[..., 2]))
    np.testing.assert_allclose(pitch[:, 0], g.pitches(), atol=1e-4)
    np.testing.assert_allclose(((yaw[0] + 180) % 360) - 180, ((g.yaws() + 180) % 360) - 180, atol=1e-4)
    m = ActLoc(ActLocConfig(readout="cells", **TINY)).eval()
    lm, lmm, cam, camm = _batch(b=1)
    out = m(_inputs(lm, lmm, cam, camm))[0, 1]
    assert out.std() > 0  # the same tokens read differently from different directions


def test_test_time_turns_are_rolled_back_to_the_worlds_own_yaw(monkeypatch):
    """A stub whose P(good) is the visibility input (exactly turned with the world): averaged over turns, each rolled
    back, it must give the unturned answer; rolled the wrong way, it would not."""
    import torch

    from model.actloc import ActLocConfig
    from model.methods.methods import ActLocMethod
    from model.train import TrainConfig

    class VisibilityEcho(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.cfg, self.bias = ActLocConfig(rows=6, cols=18), torch.nn.Parameter(torch.zeros(()))

        def forward(self, batch):
            v = 8 * (batch["visibility"] - 0.5) + self.bias
            return torch.stack([-v, v], dim=1)

    rng = np.random.default_rng(5)
    xyz = np.vstack([rng.uniform([2, -1, 0], [4, 1, 3], (3500, 3)), rng.uniform([-5, -5, 0], [5, 5, 3], (500, 3))]).astype(np.float32)  # a wall at +x
    rgb, err = np.zeros((4000, 3), np.uint8), np.full(4000, 0.1, np.float32)
    center, q = rng.uniform(-2, 2, (5, 3)).astype(np.float32), np.tile(np.array([1, 0, 0, 0], np.float32), (5, 1))
    wp = np.array([[0.3, -0.2, 1.1], [-1.0, 1.5, 1.4]])
    m = ActLocMethod(VisibilityEcho(), TrainConfig(visibility=True, max_landmarks=64))
    once = m.predict(xyz, rgb, err, center, q, wp, [0, 1])
    m.turns = 3  # 0, 6 and 12 columns
    import model.inputs as inputs

    counted = []
    real = inputs.visibility_input
    monkeypatch.setattr(inputs, "visibility_input", lambda *a, **k: counted.append(1) or real(*a, **k))
    np.testing.assert_allclose(m.predict(xyz, rgb, err, center, q, wp, [0, 1]), once, atol=1e-6)  # the count rolled with each turn
    assert len(counted) == len(wp)  # counted once per waypoint, not once per turn
    turned = m.run(m.batch(xyz, rgb, err, center, q, wp, [0, 1], shift=6))
    assert np.abs(turned - once).max() > 0.2 and np.abs(np.roll(turned, -6, axis=2) - once).max() < 0.01
    a, b = (m.batch(xyz, rgb, err, center, q, wp[:1], [k])["landmarks"] for k in (0, (0, 1)))
    assert not torch.equal(a, b)  # a second draw is another subsample of the 4000 landmarks


def test_a_turn_crops_what_turning_the_whole_map_crops():
    """Test-time turns rotate only the landmarks the turned crop can hold: the model's inputs are those of turning every
    landmark, bit for bit, at turns that put box corners on the candidates' cylinder (45 deg), with reliability."""
    from model.inputs import SampleConfig, inference_item, turned_crop_candidates

    rng = np.random.default_rng(8)
    xyz = rng.uniform([-9, -9, -1], [9, 9, 4], (20_000, 3)).astype(np.float32)
    rgb, err, track = rng.integers(0, 255, (len(xyz), 3)), rng.uniform(0, 0.6, len(xyz)).astype(np.float32), rng.integers(2, 9, len(xyz))
    center, q = rng.uniform(-3, 3, (40, 3)), rng.normal(size=(40, 4))
    cfg, x = SampleConfig(max_landmarks=128, max_cameras=16, reliability=True), np.array([0.4, -0.3, 1.2])
    for theta in (20.0, 45.0, 135.0, 300.0):
        full = inference_item(*_turned(xyz, rgb, err, center, q, x, theta, None), x, cfg, np.random.default_rng(1), track=track)
        near = turned_crop_candidates(xyz, x, cfg.crop_half_extent_m)
        assert near.mean() < 0.6
        few = inference_item(*_turned(xyz, rgb, err, center, q, x, theta, near), x, cfg, np.random.default_rng(1), track=track[near])
        for key in ("landmarks", "cameras"):
            assert torch.equal(full[key], few[key])


def _turned(xyz, rgb, err, center, q, x, theta, near):
    from model.inputs import rotate_map

    sel = slice(None) if near is None else near
    pts, cen, quat = rotate_map(xyz[sel], center, q, x, theta)
    return pts, rgb[sel], err[sel], cen, quat


def test_the_recipe_latency_check_times_the_chosen_model_end_to_end_at_every_grid():
    from benchmarks.model import recipe_latency

    rows = recipe_latency({"size": "tiny", "visibility": True, "max_cameras": 8}, turns=(1, 2), n=2000, cameras=20, repeat=1)
    assert [r[0].split(", ")[2] for r in rows] == ["6x18"] * 3 + ["12x36"] * 3 + ["24x72"] * 3
    assert all(ms > 0 for _, ms, _ in rows) and "visibility True" in rows[0][2]
    plain = [(r, rows[i - 1]) for i, r in enumerate(rows) if r[0].endswith("the plain way")]  # each beside its one-turn row
    assert len(plain) == 3 and all(f"({p[1] / f[1]:.2f}x the row above)" in p[2] for p, f in plain)


def test_a_count_weight_multiplies_the_odds_by_the_count_and_a_large_one_picks_max_visibilitys_cell():
    """predict with a count weight is the model's answer, odds times ((1 + n) / (1 + n_max)) ** W; large W, max-vis's argmax."""
    from model.methods.baselines import max_visibility
    from model.methods.methods import ActLocMethod, count_weighted
    from model.train import TrainConfig

    torch.manual_seed(0)
    rng = np.random.default_rng(6)
    xyz = np.vstack([rng.uniform([1, -3, 0], [4, 3, 3], (3000, 3)), rng.uniform([-4, -4, 0], [4, 4, 3], (800, 3))]).astype(np.float32)
    rgb, err = rng.integers(0, 255, (len(xyz), 3)).astype(np.uint8), np.full(len(xyz), 0.1, np.float32)
    center, q = rng.uniform(-2, 2, (6, 3)).astype(np.float32), np.tile(np.array([1, 0, 0, 0], np.float32), (6, 1))
    wp = np.array([[0.3, -0.2, 1.1], [-1.0, 1.5, 1.4], [0.0, 0.0, 2.0]])
    m = ActLocMethod(ActLoc(ActLocConfig(rows=6, cols=18, visibility=True, **TINY)), TrainConfig(visibility=True, max_landmarks=64))
    plain = m.predict(xyz, rgb, err, center, q, wp, [0, 1, 2])
    counts = np.stack([max_visibility(xyz, x, *m.view) for x in wp])
    for w in (0.1, 0.3):
        m.count_weight = w
        got = m.predict(xyz, rgb, err, center, q, wp, [0, 1, 2])
        np.testing.assert_array_equal(got, count_weighted(plain, m.visibility(xyz, err, wp), w))
        odds = lambda p: p.astype(np.float64) / (1 - p.astype(np.float64))  # noqa: E731
        ok = (got > 1e-4) & (plain < 0.999)  # float32 answers near 0 or 1 keep few digits of their odds
        assert ok.mean() > 0.3
        best = counts.max(axis=(1, 2), keepdims=True)
        np.testing.assert_allclose((odds(got) / odds(plain))[ok], (((1 + counts) / (1 + best)) ** w)[ok], rtol=2e-3)
        assert (got <= plain + 1e-6).all() and np.isclose(got, plain, atol=1e-6).any(axis=(1, 2)).all()  # the best cell keeps its answer
    m.count_weight = 1e4  # the top counts differ by < 0.1 %
    big = m.predict(xyz, rgb, err, center, q, wp, [0, 1, 2]).reshape(len(wp), -1)
    assert (np.sort(counts.reshape(len(wp), -1), axis=1)[:, -1] > np.sort(counts.reshape(len(wp), -1), axis=1)[:, -2]).all()  # unique maxima
    np.testing.assert_array_equal(big.argmax(1), counts.reshape(len(wp), -1).argmax(1))
    assert (plain.reshape(len(wp), -1).argmax(1) != big.argmax(1)).any()  # the weight changed a choice


def test_test_time_settings_parse_a_count_weight_and_refuse_nonsense():
    from benchmarks.tta import parse_settings
    from pipeline.errors import InputError

    assert parse_settings("1x1,2x3,1x1w0.5") == [(1, 1, 0.0), (2, 3, 0.0), (1, 1, 0.5)]
    assert parse_settings("1x1w") == [(1, 1, 0.0)]  # an empty weight is none
    for bad in ("1x1w-1", "0x1", "1x1wnan", "1x"):
        with pytest.raises(InputError, match="--settings"):
            parse_settings(bad)
