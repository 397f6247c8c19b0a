import numpy as np
import pytest

from model.planning import planning
from pipeline.geometry import Grid

G = Grid(6, 18)  # pitch 60..-40 by 20, yaw -180..160 by 20


def _cell(yaw: float, pitch: float) -> int:
    return int(np.flatnonzero(np.isclose(G.pitches(), pitch))[0] * G.cols + np.flatnonzero(np.isclose(G.yaws(), yaw))[0])


def test_turn_angles_are_the_rotation_between_known_views():
    turn = planning.turn_angles(G)
    assert turn[_cell(0, 0), _cell(20, 0)] == pytest.approx(20.0)
    assert turn[_cell(-180, 0), _cell(160, 0)] == pytest.approx(20.0)  # yaw wraps
    assert turn[_cell(0, 0), _cell(0, 20)] == pytest.approx(20.0)
    assert turn[_cell(0, 0), _cell(40, 0)] == pytest.approx(40.0)
    assert turn[_cell(0, 0), _cell(180 - 360, 0)] == pytest.approx(180.0)
    d = turn[_cell(0, 0), _cell(20, 20)]
    assert 20.0 < d < 30.0  # a diagonal step is within the 30 degree rule, two cells are not
    np.testing.assert_allclose(turn, turn.T, atol=1e-9)
    assert np.allclose(np.diag(turn), 0.0, atol=1e-5)


def test_viterbi_finds_the_best_sequence_under_the_scoring_rule_of_a_hand_built_grid():
    """Brute force over every sequence of 3 frames: a frame counts only when it turns <= 30 degrees."""
    rng = np.random.default_rng(0)
    P = rng.random((3, G.rows, G.cols))
    turn = planning.turn_angles(G)
    dist = planning.cell_steps(G)
    for lam in (0.0, 0.05):
        got = planning.viterbi(P, turn, 30.0, dist, lam)
        S = P.reshape(3, -1)
        ok = turn <= 30.0 + 1e-9
        total = S[0][:, None, None] + (S[1][None, :] * ok)[:, :, None] - lam * dist[:, :, None]
        total = total + (S[2][None, :] * ok)[None, :, :] - lam * dist[None, :, :]
        assert planning.rule_score(P, got, turn) - lam * dist[got[:-1], got[1:]].sum() == pytest.approx(total.max())


def test_the_oracle_gives_up_a_frame_to_jump_when_that_pays():
    """The counterexample of the hard-limit oracle: 6 frames, the good cell moves 100 degrees after the first. A
    planner that jumps loses one frame (5 hits); one that never breaks the limit gets 3 at best."""
    P = np.zeros((6, G.rows, G.cols))
    a, far = _cell(0, 0), _cell(100, 0)
    P[0].flat[a] = 1.0
    for t in range(1, 6):
        P[t].flat[far] = 1.0
    turn = planning.turn_angles(G)
    greedy = planning.greedy(P, planning.cell_steps(G), 0.0)
    got = planning.viterbi(P, turn, 30.0)
    assert planning.rule_score(P, greedy, turn) == 5.0
    assert planning.rule_score(P, got, turn) == 5.0 and got[0] == a and np.all(got[2:] == far)  # frame 1 is given up
    for seed in range(20):  # and no planner beats it, on random hits
        H = (np.random.default_rng(seed).random((8, G.rows, G.cols)) > 0.9).astype(float)
        best = planning.rule_score(H, planning.viterbi(H, turn, 30.0), turn)
        assert best >= planning.rule_score(H, planning.greedy(H, planning.cell_steps(G), 0.02), turn)
        assert best >= planning.rule_score(H, H.reshape(8, -1).argmax(1), turn)


def test_viterbi_stays_within_the_limit_when_a_jump_costs_more_than_it_gains():
    P = np.zeros((3, G.rows, G.cols))
    a, far = _cell(0, 0), _cell(100, 0)
    P[0].flat[a] = 1.0
    P[1].flat[far] = 1.0  # 100 degrees away: jumping there loses frame 1 and jumping back loses frame 2
    P[2].flat[a] = 1.0
    got = planning.viterbi(P, planning.turn_angles(G), 30.0)
    assert got[0] == a and got[2] == a and got[1] != far
    greedy = planning.greedy(P, planning.cell_steps(G), 0.0)
    assert greedy[1] == far  # greedy with no smoothness jumps and breaks the rule


def test_a_hard_limit_never_turns_past_it_even_where_a_jump_pays():
    P = np.zeros((6, G.rows, G.cols))
    a, far = _cell(0, 0), _cell(100, 0)
    P[:2, a // G.cols, a % G.cols] = 1.0
    P[2:, far // G.cols, far % G.cols] = 1.0  # the soft rule: a, a, a lost jump, far x 3 = 5; a hard limit gets 4 at best
    turn = planning.turn_angles(G)
    got = planning.viterbi(P, turn, 30.0, hard=True)
    assert planning.turns_along(got, turn).max() <= 30.0 + 1e-9 and planning.rule_score(P, got, turn) == 4.0
    assert planning.rule_score(P, got, turn) < planning.rule_score(P, planning.viterbi(P, turn, 30.0), turn)


def test_greedy_released_planner_prefers_near_cells_on_ties():
    P = np.zeros((2, G.rows, G.cols))
    a = _cell(0, 0)
    P[0].flat[a] = 1.0
    P[1].flat[_cell(20, 0)] = 0.5
    P[1].flat[_cell(-140, 0)] = 0.52  # slightly better, 7 columns away: 0.52 - 0.14 < 0.5 - 0.02
    got = planning.greedy(P, planning.cell_steps(G), planning.RELEASED_LAMBDA)
    assert list(got) == [a, _cell(20, 0)]


def test_forward_facing_follows_straight_and_l_shaped_paths():
    g = Grid(6, 36)  # 10 degree columns: north (90) is a cell
    row0 = int(np.flatnonzero(np.isclose(g.pitches(), 0.0))[0]) * g.cols
    east, north = row0 + 18, row0 + 27  # yaw -180 + 10 * col
    straight = np.tile([2.0, 0.0, 0.1], (5, 1))
    assert set(planning.forward_facing(straight, g)) == {east}
    l_shape = np.array([[1.0, 0, 0]] * 3 + [[0, 1.0, 0]] * 3)  # east, then a left turn to north
    assert list(planning.forward_facing(l_shape, g)) == [east] * 3 + [north] * 3


def test_mahalanobis_distance_weights_pitch_and_yaw_by_their_sigmas():
    D = planning.mahalanobis(G, sigma_pitch_deg=20.0, sigma_yaw_deg=40.0)
    assert D[_cell(0, 0), _cell(0, 20)] == pytest.approx(1.0)
    assert D[_cell(0, 0), _cell(40, 0)] == pytest.approx(1.0)
    assert D[_cell(-180, 0), _cell(160, 0)] == pytest.approx(0.5)
    np.testing.assert_allclose(D, D.T)
