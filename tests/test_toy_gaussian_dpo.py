import numpy as np
import pytest

from labcore.toy.gaussian_dpo import dpo_gradient_descent_1d, dpo_margin_1d, gaussian_logpdf


def test_margin_closed_form_matches_densities():
    for mu in (-1.0, 0.0, 0.3, 4.0):
        direct = gaussian_logpdf(0.2, mu, 0.5) - gaussian_logpdf(-0.1, mu, 0.5)
        assert dpo_margin_1d(mu, 0.2, -0.1, 0.5) == pytest.approx(direct)


def test_margin_is_linear_in_mu_with_the_stated_slope():
    mus = np.linspace(-3, 3, 7)
    m = dpo_margin_1d(mus, 0.2, -0.1, 0.5)
    np.testing.assert_allclose(np.diff(m) / np.diff(mus), (0.2 - -0.1) / 0.25)


SETTING = dict(a_w=0.1, a_l=-0.1, mu_ref=0.0, sigma=0.37, beta=0.01, lr=0.01, steps=1000)


def test_dpo_with_adam_runs_away():
    dpo = dpo_gradient_descent_1d(**SETTING)
    assert dpo["mu"][-1] > 5.0  # far past both samples, in the direction a_w - a_l
    assert dpo["logp_w"][-1] < dpo["logp_w"][0] - 100  # the preferred action became far less likely
    assert np.all(np.diff(dpo["loss"]) <= 1e-12)  # while the loss only went down


def test_sgd_with_small_beta_barely_moves():
    sgd = dpo_gradient_descent_1d(**SETTING, optimiser="sgd")
    assert sgd["mu"][-1] < 0.1


def test_dpop_stops_where_the_preferred_likelihood_would_fall():
    dpop = dpo_gradient_descent_1d(**SETTING, dpop_lambda=50.0)
    # log pi(a_w) may not drop below the reference's: |a_w - mu| <= |a_w - mu_ref|, i.e. mu <= 0.2
    assert 0.15 < dpop["mu"][-1] < 0.2 + 1e-2
    assert dpop["logp_w"][-1] >= dpop["logp_w"][0] - 1e-2


def test_torch_descent_with_the_library_loss_matches_the_exact_numpy_run():
    from labcore.learn import objectives as obj
    from labcore.toy.gaussian_dpo import descend_1d_with_loss, dpo_gradient_descent_1d

    setting = dict(a_w=0.1, a_l=-0.1, mu_ref=0.0, sigma=float(np.exp(-1)), lr=0.01, steps=300)
    exact = dpo_gradient_descent_1d(beta=0.01, **setting)
    torch_run = descend_1d_with_loss(lambda pw, pl, rw, rl: obj.dpo_loss(pw, pl, rw, rl, 0.01), **setting)
    np.testing.assert_allclose(torch_run["mu"], exact["mu"], atol=1e-6)
    np.testing.assert_allclose(torch_run["loss"], exact["loss"], atol=1e-9)
    inside = descend_1d_with_loss(lambda pw, pl, rw, rl: obj.dpop_loss(pw, pl, rw, rl, 0.01, 50.0, "inside"), **setting)
    np.testing.assert_allclose(inside["mu"], dpo_gradient_descent_1d(beta=0.01, dpop_lambda=50.0, **setting)["mu"], atol=1e-6)
