import numpy as np
import pytest

from labcore.toy import soft_value_iteration
from labcore.toy.gridworld import GridWorldConfig, make_gridworld, mix_policies
from labcore.toy.sampling import sample_categorical, sample_trajectories
from labcore.toy.segments import ranking_report, segment_sums


def test_gridworld_geometry():
    g = make_gridworld(GridWorldConfig(n_rows=3, n_cols=4, goal=(0, 3), slip=0.0))
    # Manhattan distance on an open grid
    for s in range(12):
        r, c = g.cell(s)
        assert g.distance_to_goal[s] == abs(r - 0) + abs(c - 3)
    bottom_left = 2 * 4 + 0
    # up and right shorten the distance there; down bumps the wall; left bumps the wall
    np.testing.assert_array_equal(g.good_move[bottom_left], [1, 0, 0, 1])
    # without slip, 'right' from the bottom-left corner goes one cell right
    assert g.mdp.P[bottom_left, 3, bottom_left + 1] == 1.0
    # the goal pays once and restarts elsewhere
    assert np.all(g.mdp.R[g.goal_state] == 1.0) and g.mdp.R.sum() == 4.0
    assert g.mdp.P[g.goal_state, 0, g.goal_state] == 0.0


def test_slip_spreads_probability():
    g = make_gridworld(GridWorldConfig(n_rows=3, n_cols=3, goal=(0, 0), slip=0.2))
    centre = 4
    np.testing.assert_allclose(g.mdp.P[centre, 0, [1, 7, 3, 5]], [0.85, 0.05, 0.05, 0.05])


def test_bad_grid():
    with pytest.raises(ValueError, match="outside"):
        make_gridworld(GridWorldConfig(goal=(9, 9)))


def test_sample_categorical_frequencies():
    rng = np.random.default_rng(0)
    draws = sample_categorical(np.tile([0.2, 0.0, 0.8], (50_000, 1)), rng)
    counts = np.bincount(draws, minlength=3) / 50_000
    np.testing.assert_allclose(counts, [0.2, 0.0, 0.8], atol=0.01)


def test_trajectories_follow_the_policy_and_are_seeded():
    g = make_gridworld(GridWorldConfig(n_rows=4, n_cols=4, goal=(0, 3)))
    opt = soft_value_iteration(g.mdp, 0.01)
    beh = mix_policies(opt.pi, np.full_like(opt.pi, 0.25), 0.5)
    a = sample_trajectories(g.mdp, beh, np.zeros(500, int), 20, np.random.default_rng(3))
    b = sample_trajectories(g.mdp, beh, np.zeros(500, int), 20, np.random.default_rng(3))
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.states[:, 1:], a.next_states[:, :-1])
    np.testing.assert_array_equal(a.rewards, g.mdp.R[a.states, a.actions])
    with pytest.raises(ValueError, match="policy_ids"):
        sample_trajectories(g.mdp, beh, np.array([1]), 5, np.random.default_rng(0))


def test_segment_sums_hand_computed():
    x = np.arange(12, dtype=float).reshape(2, 6)
    valid = np.ones_like(x, dtype=bool)
    valid[1, 4:] = False
    np.testing.assert_array_equal(segment_sums(x, valid, 3), [0 + 1 + 2, 3 + 4 + 5, 6 + 7 + 8, 9])
    with pytest.raises(ValueError, match="length"):
        segment_sums(x, valid, 7)


def test_ranking_report_extremes():
    rng = np.random.default_rng(0)
    ref = rng.normal(size=200)
    perfect = ranking_report(2 * ref + 1, ref, rng)
    assert perfect.pairwise_accuracy == 1.0 and perfect.kendall_tau == pytest.approx(1.0)
    constant = ranking_report(np.zeros(200), ref, rng)
    assert constant.pairwise_accuracy == 0.5 and constant.informative_share == 0.0
    reversed_ = ranking_report(-ref, ref, rng)
    assert reversed_.pairwise_accuracy == 0.0
