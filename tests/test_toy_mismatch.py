"""The likelihood-mismatch experiment: the claims notebook 01 makes, checked independently."""

import numpy as np
import pytest
from scipy.special import logit

from labcore.toy.mismatch import (
    EXPERT,
    MismatchConfig,
    S1,
    S2,
    TOWARD_S1,
    boundary_weight,
    exact_label_matrix,
    exact_pairs,
    fitted_margin,
    label_free_margin_closed_form,
    method_margins,
    optimal_margin,
    pooled_margin,
    pooled_threshold,
    sample_preferences,
    sampled_pairs,
    segment_types,
)


def test_types_are_a_distribution_and_labels_are_antisymmetric():
    cfg = MismatchConfig(slip=0.2, expert_weight=0.3)
    assert segment_types(cfg).prob.sum() == pytest.approx(1.0)
    for labels in ("return", "regret"):
        Y = exact_label_matrix(cfg, labels)
        np.testing.assert_allclose(Y + Y.T, 1.0, atol=1e-12)


def test_return_labels_hand_computed():
    cfg = MismatchConfig(slip=0.0, expert_weight=0.5)
    types = segment_types(cfg)
    Y = exact_label_matrix(cfg, "return")
    i = np.flatnonzero((types.label == EXPERT) & (types.next_state == S1) & (types.first_action == TOWARD_S1))[0]
    j = np.flatnonzero((types.label == EXPERT) & (types.next_state == S2))[0]
    # an expert in s1 wins against an expert in s2 exactly when it plays good there (20 beats 15 and 10)
    assert Y[i, j] == pytest.approx(0.95)


def test_optimal_first_action_is_toward_s1_and_shrinks_with_slip():
    margins = [optimal_margin(MismatchConfig(slip=s)) for s in (0.0, 0.2, 0.4)]
    assert margins[0] > margins[1] > margins[2] > 0


@pytest.mark.parametrize("slip", [0.0, 0.25, 0.45])
@pytest.mark.parametrize("weight", [0.2, 0.47, 0.6])
def test_label_free_fit_equals_closed_form(slip, weight):
    cfg = MismatchConfig(slip=slip, expert_weight=weight)
    fit = fitted_margin(exact_pairs(cfg, "label_free", "return"))
    assert fit == pytest.approx(label_free_margin_closed_form(cfg), abs=1e-6)


def test_closed_form_hand_value():
    # slip 0: P(toward_s1 wins) = p = w 0.95 + (1 - w) 0.1
    cfg = MismatchConfig(slip=0.0, expert_weight=0.3)
    p = 0.3 * 0.95 + 0.7 * 0.1
    assert label_free_margin_closed_form(cfg) == pytest.approx(logit(p))


def test_boundaries():
    cfg = MismatchConfig()
    assert boundary_weight(cfg, 0.5) == pytest.approx(0.4 / 0.85)
    assert pooled_threshold(cfg) == pytest.approx(2 / 3)
    for w, sign in ((0.6, -1), (0.7, 1)):  # pooled boundary at w = (2/3 - 0.1)/0.85 = 0.667
        assert np.sign(pooled_margin(MismatchConfig(expert_weight=w))) == sign


@pytest.mark.parametrize("weight", [0.3, 0.4, 0.5, 0.6, 0.7])
def test_issue_fit_label_free_wrong_below_half_ppl_right(weight):
    """The quick fit reported in the issue: expert 0.95, novice 0.1, uniform first action, return labels."""
    margins = method_margins(MismatchConfig(expert_weight=weight), "return")
    assert margins["ppl"] > 0
    assert (margins["label_free"] > 0) == (weight > 0.4 / 0.85)


@pytest.mark.parametrize("slip", [0.0, 0.2, 0.4])
@pytest.mark.parametrize("weight", [0.1, 0.5, 0.9])
def test_ppl_with_expected_lookahead_recovers_optimal_under_regret_labels(slip, weight):
    cfg = MismatchConfig(slip=slip, expert_weight=weight)
    assert fitted_margin(exact_pairs(cfg, "ppl_expected", "regret")) == pytest.approx(optimal_margin(cfg), rel=1e-4)


def test_sampling_is_seeded_and_matches_exact_frequencies():
    cfg = MismatchConfig(slip=0.2, expert_weight=0.4)
    a = sample_preferences(cfg, 20_000, "return", np.random.default_rng(7))
    b = sample_preferences(cfg, 20_000, "return", np.random.default_rng(7))
    np.testing.assert_array_equal(a.label, b.label)
    assert np.mean(a.policy_id == EXPERT) == pytest.approx(0.4, abs=0.01)
    reached_s1 = a.next_state[a.first_action == TOWARD_S1]
    assert np.mean(reached_s1 == S1) == pytest.approx(0.8, abs=0.01)
    # the finite-data label-free fit approaches the exact one
    exact = fitted_margin(exact_pairs(cfg, "label_free", "return"))
    assert fitted_margin(sampled_pairs(cfg, a, "label_free")) == pytest.approx(exact, abs=0.05)


def test_bad_config():
    with pytest.raises(ValueError, match="slip"):
        MismatchConfig(slip=0.5)
    with pytest.raises(ValueError, match="expert_weight"):
        MismatchConfig(expert_weight=1.5)
    with pytest.raises(ValueError, match="labels"):
        exact_label_matrix(MismatchConfig(), "votes")
