"""ActLoc's inputs from the map's tracks (model.inputs.WaypointTracks, model.observations.track_features) and the
cell readout's attention bias, on cases whose answer is known by construction."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model import observations as O
from model.actloc import ActLoc, ActLocConfig
from model.inputs import MapTracks, SampleConfig, WaypointTracks, bias_columns, landmark_features, model_inputs, rotate_map
from model.methods.methods import ActLocMethod, MapLevel, Matchable
from model.train import TrainConfig, model_config
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics

K, GRID = Intrinsics(), Grid(6, 18)
F = {n: i for i, n in enumerate(O.TRACK_FEATURES)}


def _wall_scene():
    """A textured wall 2 m ahead of the waypoint (+x), a landmark hidden behind it, one seen only from its far side,
    one seen from behind the query and one no camera observed."""
    x = np.array([0.0, 0.0, 1.5])
    yy, zz = np.meshgrid(np.arange(-0.5, 0.51, 0.05), np.arange(1.0, 2.01, 0.05))
    wall = np.column_stack([np.full(yy.size, 2.0), yy.ravel(), zz.ravel()])
    extra = np.array([[4.0, 0.1, 1.6], [0.0, 3.0, 1.5], [0.0, -3.0, 1.5], [-3.0, 0.0, 1.5]])  # hidden, far side, from behind, unseen
    xyz = np.vstack([wall, extra])
    centers = np.array([[-1.0, 0.0, 1.5], [0.0, 6.0, 1.5], [0.0, 1.0, 1.5]])
    n = len(wall)
    pairs = [(k, 0) for k in range(n + 1)] + [(n + 1, 1), (n + 2, 2)]
    obs = O.Observations(np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs]))
    return x, xyz, centers, obs, n


def test_track_features_say_seen_from_here_seen_from_behind_hidden_and_never_seen():
    x, xyz, centers, obs, n = _wall_scene()
    wt = WaypointTracks.at(xyz, centers, MapTracks.of(xyz, obs), x)
    f = wt.features(np.array([n, n + 1, n + 2, n + 3]))
    hidden, far_side, behind, unseen = f
    assert hidden[F["unoccluded"]] == 0 and hidden[F["angle_like"]] < 0.05  # seen from the query's side, but walled off
    assert far_side[F["angle_any"]] > 0.95 and far_side[F["cos_mean"]] < -0.99  # the map saw only its back
    assert behind[F["angle_any"]] < 0.01 and behind[F["cos_mean"]] > 0.99 and behind[F["unoccluded"]] == 1
    assert behind[F["log_near"]] == pytest.approx(np.log2(3.0 / 4.0) / 4, abs=1e-4)  # the query stands at 3/4 the distance
    assert unseen[F["angle_any"]] == 1 and unseen[F["resultant"]] == 0
    assert wt.features(np.arange(n)).mean(axis=0)[F["unoccluded"]] > 0.98  # the wall sees itself
    # unchanged by a turn of the world about the waypoint's vertical (what the rotation augmentation relies on)
    xyz2, c2, _ = rotate_map(xyz, centers, np.tile([1.0, 0, 0, 0], (len(centers), 1)), x, 80.0)
    f2 = WaypointTracks.at(xyz2, c2, MapTracks.of(xyz2, obs), x).features(np.array([n, n + 1, n + 2, n + 3]))
    np.testing.assert_allclose(f2, f, atol=1e-4)


def test_the_matchable_grid_is_the_matchable_baselines_count_per_cell():
    x, xyz, centers, obs, n = _wall_scene()
    wt = WaypointTracks.at(xyz, centers, MapTracks.of(xyz, obs), x)
    grids = wt.grids(np.zeros(len(xyz)), GRID, K, SampleConfig())
    counts = np.rint(np.expm1(grids * 8.0))
    L = MapLevel("wall", 0, xyz.astype(np.float32), np.zeros((len(xyz), 3), np.uint8), np.zeros(len(xyz), np.float32), centers,
                 np.tile([1.0, 0, 0, 0], (3, 1)), x[None], np.zeros((1, 6, 18)), np.zeros((1, 6, 18)), GRID, K, obs=obs)  # fmt: skip
    np.testing.assert_array_equal(counts[2], np.floor(Matchable().score(L, 0)["matchable"]))  # seen like and unhidden
    assert counts[0].sum() > counts[2].sum()  # the seen-like count alone also counts the hidden landmark
    assert (counts[1] >= counts[2]).all() and (counts[0] >= counts[2]).all()


def test_track_tokens_carry_the_features_after_the_paper_ones_and_the_bias_reads_them():
    x, xyz, centers, obs, n = _wall_scene()
    wt = WaypointTracks.at(xyz, centers, MapTracks.of(xyz, obs), x)
    cfg = SampleConfig(tracks=True, reliability=True)
    rgb, err, track = np.zeros((len(xyz), 3), np.uint8), np.zeros(len(xyz), np.float32), np.full(len(xyz), 2)
    lm, _ = model_inputs(xyz, rgb, err, centers, np.tile([1.0, 0, 0, 0], (3, 1)), x, cfg, track=track, tracks_of=wt.features)
    assert lm.shape == (len(xyz), landmark_features(cfg)) == (len(xyz), 6 + 2 + 7)
    cols = bias_columns(cfg)
    np.testing.assert_allclose(lm[:, cols], wt.features(np.arange(len(xyz)))[:, [F[t] for t in O.BIAS_TERMS]])
    with pytest.raises(ValueError, match="tracks"):
        model_inputs(xyz, rgb, err, centers, np.tile([1.0, 0, 0, 0], (3, 1)), x, cfg, track=track)


class _AlongAxis(torch.nn.Module):
    """A hand-set bias: each cell attends (almost) only to the landmarks straight along its axis."""

    def forward(self, pair):
        return 60.0 * (pair[..., :1] - 1.0)


def test_the_observation_bias_routes_each_cells_attention_by_its_ray():
    cfg = ActLocConfig(variant="landmarks", readout="cells", dim=32, heads=4, ffn=64, self_layers=0, head_hidden=32, dropout=0.0,
                       landmark_features=8, bias_columns=(6, 7))  # fmt: skip
    m = ActLoc(cfg).eval()
    m.readout.bias = _AlongAxis()
    ahead, behind = torch.tensor([3.0, 0.0, 0.0]), torch.tensor([-3.0, 0.0, 0.0])
    lm = torch.zeros(1, 2, 8)
    lm[0, 0, :3], lm[0, 1, :3] = ahead, behind
    mask = torch.ones(1, 2, dtype=torch.bool)
    batch = {"landmarks": lm, "landmark_mask": mask, "cameras": torch.zeros(1, 1, 7), "camera_mask": torch.zeros(1, 1, dtype=torch.bool)}
    ref = m(batch)
    lm2 = lm.clone()
    lm2[0, 1, 3:] = 5.0  # change what the landmark behind looks like
    out = m({**batch, "landmarks": lm2})
    yaws = Grid(6, 18).yaws()
    front, back = int(np.argmin(np.abs(yaws))), int(np.argmin(np.abs(np.abs(yaws) - 180)))
    level = int(np.argmin(np.abs(Grid(6, 18).pitches())))
    assert torch.allclose(out[0, :, level, front], ref[0, :, level, front], atol=1e-4)  # the cell looking ahead never read it
    assert not torch.allclose(out[0, :, level, back], ref[0, :, level, back], atol=1e-3)
    m.readout.bias = torch.nn.Sequential(torch.nn.Linear(5, 4))  # a learned bias: padding still changes nothing
    lm3, mask3 = torch.cat([lm, 1e3 * torch.ones(1, 3, 8)], 1), torch.cat([mask, torch.zeros(1, 3, dtype=torch.bool)], 1)
    torch.testing.assert_close(m({**batch, "landmarks": lm3, "landmark_mask": mask3}), m(batch), rtol=1e-4, atol=1e-5)


def test_a_model_that_reads_tracks_refuses_a_map_without_them_by_name():
    tcfg = TrainConfig(tracks=True, matchable=True, readout="cells", observation_bias=True, max_landmarks=64, size="tiny")
    model = ActLoc(model_config(tcfg, 6, 18, K))
    x, xyz, centers, obs, n = _wall_scene()
    L = MapLevel("wall", 0, xyz.astype(np.float32), np.full((len(xyz), 3), 90, np.uint8), np.zeros(len(xyz), np.float32), centers,
                 np.tile([1.0, 0, 0, 0], (3, 1)), x[None], np.zeros((1, 6, 18)), np.zeros((1, 6, 18)), GRID, K, name="wall", obs=obs)  # fmt: skip
    m = ActLocMethod(model, tcfg)
    p = m.score(L, 0)["actloc"]
    assert p.shape == (6, 18) and np.isfinite(p).all()
    L.obs = None
    m._tracks = (None, None)
    with pytest.raises(InputError, match="wall.*has no tracks"):
        m.score(L, 0)
    with pytest.raises(InputError, match="observation-bias"):
        model_config(TrainConfig(observation_bias=True, readout="cells"), 6, 18)


def test_the_paper_faithful_ablation_is_named_beside_a_model_that_reads_more(tmp_path):
    from dataclasses import asdict

    from model import registry
    from model.methods.methods import actloc_methods
    from model.train import config_dict

    paths = []
    for k, tcfg in enumerate((TrainConfig(visibility=True, tracks=True, size="tiny"), TrainConfig(size="tiny"), TrainConfig(size="tiny"))):
        mcfg = model_config(tcfg, 6, 18, K)
        state = {"model": ActLoc(mcfg).state_dict(), "model_config": asdict(mcfg), "train_config": config_dict(tcfg), "meta": {}}
        registry.save(state, tmp_path / f"{k}.pt")
        paths.append(tmp_path / f"{k}.pt")
    names = [m.name for m in actloc_methods(paths, {"name": "v", "splits": {"test": ["h"]}}, "test")]
    assert names == ["actloc", "actloc_paper", "actloc_full"]
    assert [m.name for m in actloc_methods(paths[1:2], {"name": "v", "splits": {"test": ["h"]}}, "test")] == ["actloc"]  # alone it is ActLoc
