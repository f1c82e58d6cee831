import dataclasses

import numpy as np
import pytest
from scipy.special import expit

from labcore.data.labels import TEACHERS, Teacher, return_labels, sample_segment_pairs, report_rule_pairs, report_rule_label
from labcore.sim.envs import EnvSpec
from labcore.sim.rollouts import Episode, EpisodeJob


def fake_episode(rewards, success_at=None, episode_id=0):
    T = len(rewards)
    success = np.zeros(T, bool)
    if success_at is not None:
        success[success_at] = True
    z = np.zeros((T, 2))
    return Episode(np.zeros((T + 1, 3)), z, z, z, z, np.zeros(T), np.asarray(rewards, float), np.zeros(T, bool),
                   np.zeros(T, bool), success, "p", EpisodeJob(EnvSpec("dmc/point_mass-easy"), 0), episode_id=episode_id)


def test_the_course_report_rule():
    win, lose = fake_episode([0, 0, 1], success_at=2), fake_episode([5, 5, 5])
    assert report_rule_label(win, lose) == 1.0 and report_rule_label(lose, win) == 0.0
    assert report_rule_label(lose, fake_episode([9, 9, 9])) == 0.5  # two failures tie
    early, late = fake_episode([1, 0, 0], success_at=0), fake_episode([0, 0, 1], success_at=2)
    assert report_rule_label(early, late) == 1.0  # discounting favours the earlier reward
    pairs = report_rule_pairs([dataclasses.replace(e, episode_id=i) for i, e in enumerate([win, lose, early, late])], 2, np.random.default_rng(0))
    assert len(pairs) == 8 and all(p.episode_a != p.episode_b for p in pairs)


def segment_rewards(n, rng):
    return rng.uniform(0, 10, size=(n, 2, 16))


def test_oracle_is_return_order():
    rng = np.random.default_rng(0)
    r = segment_rewards(1000, rng)
    labels, answered = TEACHERS["oracle"].label(r, rng)
    assert answered.all()
    np.testing.assert_array_equal(labels, return_labels(r.sum(-1)))


def test_mistake_rate_matches_parameter():
    rng = np.random.default_rng(1)
    r = segment_rewards(20_000, rng)
    labels, _ = Teacher(mistake=0.1).label(r, rng)
    rate = np.mean(labels != return_labels(r.sum(-1)))
    assert abs(rate - 0.1) < 4 * np.sqrt(0.1 * 0.9 / 20_000)


def test_equal_and_skip_follow_their_thresholds():
    rng = np.random.default_rng(2)
    r = segment_rewards(5000, rng)
    S = r.sum(-1)
    margin = np.mean(np.abs(S))
    labels, _ = Teacher(equal_fraction=0.1).label(r, rng)
    np.testing.assert_array_equal(labels == 0.5, np.abs(S[:, 0] - S[:, 1]) < 0.1 * margin)
    _, answered = Teacher(skip_fraction=0.9).label(r, rng)
    np.testing.assert_array_equal(answered, S.max(1) > 0.9 * margin)


def test_a_myopic_teacher_skips_and_ties_on_plain_sums_as_b_pref_does():
    # plain sums 10 and 9.5 (a tie at equal 0.1 * m); myopic returns 0.81 * 10 = 8.1 and 9.5 would not tie
    r = np.array([[[10.0, 0.0, 0.0], [0.0, 0.5, 9.0]]])
    labels, answered = Teacher(myopic_gamma=0.9, equal_fraction=0.1).label(r, np.random.default_rng(0))
    assert answered.all() and labels[0] == 0.5


def test_stochastic_teacher_follows_bradley_terry_on_raw_returns():
    rng = np.random.default_rng(3)
    # one fixed query asked many times: B-Pref's P = sigmoid(beta dR) on the returns themselves
    r = np.tile(np.array([[[1.5] * 4, [1.25] * 4]]), (40_000, 1, 1))
    labels, _ = Teacher(beta=1.0).label(r, rng)
    p = expit(1.0 * (6.0 - 5.0))
    assert abs(labels.mean() - p) < 4 * np.sqrt(p * (1 - p) / 40_000)


def test_the_lab_scaled_stochastic_teacher_divides_by_the_mean_absolute_return():
    rng = np.random.default_rng(3)
    r = np.tile(np.array([[[6.0] * 4, [5.0] * 4]]), (40_000, 1, 1))
    labels, _ = Teacher(beta=1.0, beta_scale="mean_abs_return").label(r, rng)
    R = r.sum(-1)
    p = expit((R[0, 0] - R[0, 1]) / np.mean(np.abs(R)))
    assert abs(labels.mean() - p) < 4 * np.sqrt(p * (1 - p) / 40_000)


def test_exact_ties_go_to_the_first_segment_as_in_b_pref_or_to_one_half():
    r = np.ones((3, 2, 4))
    assert Teacher().label(r, np.random.default_rng(0))[0].tolist() == [1.0, 1.0, 1.0]
    assert Teacher(exact_ties="half").label(r, np.random.default_rng(0))[0].tolist() == [0.5, 0.5, 0.5]


def bpref_get_label(r_1, r_2, thres_skip, thres_equal, gamma):
    """B-Pref's ``RewardModel.get_label`` (rll-research/BPref, reward_model.py) without its beta and mistake
    branches, transcribed step by step: rewards ``[B, T, 1]``; labels ``1`` = second segment preferred, ``-1`` = equal."""
    sum_1, sum_2 = r_1.sum(1), r_2.sum(1)
    keep = np.ones(len(r_1), bool)
    if thres_skip > 0:
        keep = (np.maximum(sum_1, sum_2) > thres_skip).reshape(-1)
        r_1, r_2 = r_1[keep], r_2[keep]
        sum_1, sum_2 = r_1.sum(1), r_2.sum(1)
    margin_index = (np.abs(sum_1 - sum_2) < thres_equal).reshape(-1)
    t_1, t_2 = r_1.copy(), r_2.copy()
    for index in range(r_1.shape[1] - 1):
        t_1[:, :index + 1] *= gamma
        t_2[:, :index + 1] *= gamma
    labels = 1 * (t_1.sum(1) < t_2.sum(1))
    labels[margin_index] = -1
    return keep, labels.reshape(-1)


@pytest.mark.parametrize("skip, equal, gamma", [(0, 0, 1.0), (0.7, 0, 1.0), (0, 0.1, 1.0), (0, 0, 0.9), (0.5, 0.2, 0.8)])
def test_deterministic_teachers_give_b_prefs_own_answers(skip, equal, gamma):
    rng = np.random.default_rng(11)
    r = np.round(rng.uniform(0, 3, size=(4000, 2, 6)), 1)  # rounding makes exact ties happen
    margin = np.mean(np.abs(r.sum(-1)))
    keep, theirs = bpref_get_label(r[:, 0, :, None], r[:, 1, :, None], skip * margin, equal * margin, gamma)
    ours, answered = Teacher(skip_fraction=skip, equal_fraction=equal, myopic_gamma=gamma).label(r, rng)
    np.testing.assert_array_equal(answered, keep)
    mapped = np.select([theirs == -1, theirs == 1], [0.5, 0.0], 1.0)  # B-Pref's 1 = second segment, -1 = equal
    np.testing.assert_array_equal(ours[answered], mapped)


def test_myopic_weights_hand_computed():
    rng = np.random.default_rng(4)
    r = np.array([[[10.0, 0.0, 0.0], [0.0, 0.0, 9.0]]])
    # weights 0.81, 0.9, 1: 8.1 < 9
    assert Teacher(myopic_gamma=0.9).label(r, rng)[0][0] == 0.0
    assert Teacher().label(r, rng)[0][0] == 1.0


def test_teacher_checks():
    with pytest.raises(ValueError):
        Teacher(mistake=1.5)
    with pytest.raises(ValueError, match="pairs, 2, steps"):
        Teacher().label(np.zeros((3, 16)), np.random.default_rng(0))


def test_segment_sampling():
    eps = [fake_episode(np.arange(20.0) + 100 * i, episode_id=i) for i in range(3)]
    seg = sample_segment_pairs(eps, 50, 8, np.random.default_rng(0))
    for k in range(50):
        for side in range(2):
            e, s = seg.episode[k, side], seg.start[k, side]
            np.testing.assert_array_equal(seg.rewards[k, side], eps[e].rewards[s:s + 8])
    pairs = seg.to_pairs(eps, np.ones(50))
    assert all(p.end_a - p.start_a == 8 for p in pairs)


def test_myopic_return_and_stochastic_probability_by_hand():
    from labcore.data.labels import myopic_return, stochastic_preference_probability

    assert myopic_return(np.array([1.0, 2.0, 4.0]), 0.5) == pytest.approx(0.25 * 1 + 0.5 * 2 + 4)
    np.testing.assert_allclose(myopic_return(np.ones((2, 2, 3)), 1.0), np.full((2, 2), 3.0))
    assert stochastic_preference_probability(2.0, 1.0, 3.0, 2.0) == pytest.approx(1 / (1 + np.exp(-1.5)))
    assert stochastic_preference_probability(1.0, 1.0, 7.0, 0.3) == pytest.approx(0.5)
