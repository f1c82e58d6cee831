import numpy as np
import pytest

from labcore.toy import TabularMDP, soft_policy_evaluation, soft_value_iteration


def valid_parts():
    P = np.array([[[1.0, 0.0], [0.0, 1.0]], [[0.5, 0.5], [0.0, 1.0]]])
    R = np.array([[1.0, 0.0], [0.0, 2.0]])
    return P, R, 0.9, np.array([1.0, 0.0])


def test_valid_mdp_is_frozen_copy():
    P, R, gamma, init = valid_parts()
    mdp = TabularMDP(P, R, gamma, init)
    P[0, 0, 0] = 7.0
    assert mdp.P[0, 0, 0] == 1.0
    with pytest.raises(ValueError):
        mdp.R[0, 0] = 5.0
    assert (mdp.n_states, mdp.n_actions) == (2, 2)


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda P, R, g, i: (P[:, :, :1], R, g, i), "shape"),
        (lambda P, R, g, i: (P * 0.9, R, g, i), "sum to 1"),
        (lambda P, R, g, i: (np.where(P == 1.0, 1.25, np.where(P == 0.0, -0.25, P)), R, g, i), "negative"),
        (lambda P, R, g, i: (np.where(P == 1.0, np.nan, P), R, g, i), "NaN"),
        (lambda P, R, g, i: (P, R[:1], g, i), "R must have shape"),
        (lambda P, R, g, i: (P, np.where(R == 2.0, np.inf, R), g, i), "R contains"),
        (lambda P, R, g, i: (P, R, 1.0, i), "gamma"),
        (lambda P, R, g, i: (P, R, -0.1, i), "gamma"),
        (lambda P, R, g, i: (P, R, float("nan"), i), "gamma"),
        (lambda P, R, g, i: (P, R, g, np.array([0.5, 0.4])), "init rows must sum"),
        (lambda P, R, g, i: (P, R, g, np.array([1.0, 0.0, 0.0])), "init must have shape"),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_problem(change, message):
    with pytest.raises(ValueError, match=message):
        TabularMDP(*change(*valid_parts()))


def test_bad_policy_and_alpha():
    mdp = TabularMDP(*valid_parts())
    with pytest.raises(ValueError, match="shape"):
        soft_policy_evaluation(mdp, np.ones((3, 2)) / 2, 1.0)
    with pytest.raises(ValueError, match="sum to 1"):
        soft_policy_evaluation(mdp, np.ones((2, 2)), 1.0)
    with pytest.raises(ValueError, match="NaN"):
        soft_policy_evaluation(mdp, np.array([[np.nan, 1.0], [0.5, 0.5]]), 1.0)
    for alpha in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="alpha"):
            soft_value_iteration(mdp, alpha)
