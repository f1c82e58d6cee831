"""labcore.learn.objectives against hand-computed values, finite differences, gradient signs and extreme inputs."""

import math

import pytest
import torch

from labcore.learn import objectives as obj



def sig(x):
    return 1 / (1 + math.exp(-x))


def t(*xs):
    return torch.tensor(xs, dtype=torch.float64)


def test_dpo_hand_value():
    # beta ((-1 - -2) - (-3 - -2.5)) = 0.5 * (1 + 0.5) = 0.75
    loss = obj.dpo_loss(t(-1.0), t(-3.0), t(-2.0), t(-2.5), beta=0.5)
    assert loss.item() == pytest.approx(-math.log(sig(0.75)))


def test_dpop_placements_hand_values():
    lw, ll, rw, rl = t(-3.0), t(-4.0), t(-2.0), t(-4.5)
    # margin: (-3 + 2) - (-4 + 4.5) = -1.5 ; shortfall max(0, -2 + 3) = 1
    inside = obj.dpop_loss(lw, ll, rw, rl, beta=0.5, lam=2.0, placement="inside")
    assert inside.item() == pytest.approx(-math.log(sig(0.5 * (-1.5 - 2.0))))
    outside = obj.dpop_loss(lw, ll, rw, rl, beta=0.5, lam=2.0, placement="outside")
    assert outside.item() == pytest.approx(-math.log(sig(0.5 * -1.5)) + 2.0)
    # no penalty when the preferred log-prob is above the reference
    assert obj.dpop_loss(t(-1.0), ll, rw, rl, 0.5, 2.0, "outside").item() == pytest.approx(obj.dpo_loss(t(-1.0), ll, rw, rl, 0.5).item())
    with pytest.raises(ValueError):
        obj.dpop_loss(lw, ll, rw, rl, 0.5, 2.0, "between")


def test_cpl_hand_value_and_mask():
    w, l = t(-1.0, -2.0)[None], t(-3.0, -1.0)[None]
    # S_w = 0.1 * -3 = -0.3, S_l = 0.1 * -4 = -0.4; softplus(-(-0.3 - 0.5 * -0.4)) = softplus(0.1)
    assert obj.cpl_loss(w, l, alpha=0.1, contrastive_bias=0.5).item() == pytest.approx(math.log1p(math.exp(0.1)))
    mask = t(1.0, 0.0)[None]
    assert obj.cpl_loss(w, l, 0.1, 0.5, mask, mask).item() == pytest.approx(math.log1p(math.exp(-(-0.1 - 0.5 * -0.3))))
    # CPL+BC as released: the BC term is the mean NLL over both segments, (1.5 + 2.0) / 2
    bc = obj.cpl_bc_loss(w, l, alpha=0.1, bc_weight=2.0)
    assert bc.item() == pytest.approx(math.log1p(math.exp(-(-0.3 + 0.4))) + 2.0 * 1.75)
    preferred = obj.cpl_bc_loss(w, l, alpha=0.1, bc_weight=2.0, sides="preferred")
    assert preferred.item() == pytest.approx(math.log1p(math.exp(-(-0.3 + 0.4))) + 2.0 * 1.5)
    assert torch.equal(obj.segment_nll(w, l), obj.bc_term(w, l, "both"))
    with pytest.raises(ValueError, match="sides"):
        obj.bc_term(w, l, "winner")


def test_lookahead_and_ppl_hand_value():
    kl = t(1.0, 2.0, 4.0)[None]
    g = 0.5
    # horizon 1: D = [g*2, g*4, 0]; horizon 2: D_0 = g*2 + g^2*4
    assert torch.allclose(obj.lookahead_kl(kl, g, 1), t(1.0, 2.0, 0.0)[None])
    assert torch.allclose(obj.lookahead_kl(kl, g, 2), t(1.0 + 1.0, 2.0, 0.0)[None])
    logp = t(-1.0, -1.0, -1.0)[None]
    alpha = 2.0
    S = alpha * ((-1 - 1.0) + g * (-1 - 2.0) + g * g * (-1 - 0.0))
    assert obj.ppl_score(logp, kl, alpha, g, 1).item() == pytest.approx(S)
    loss = obj.ppl_loss(logp, logp, kl, torch.zeros_like(kl), alpha, g, 1)
    S_l = alpha * (-1 - 0.5 - 0.25)
    assert loss.item() == pytest.approx(-math.log(sig(S - S_l)))


def test_gaussian_kl_closed_form_and_monte_carlo():
    mp, sp, mq, sq = t(0.3, -1.0), t(0.5, 2.0), t(0.0, 0.5), t(1.0, 1.5)
    by_hand = sum(math.log(b / a) + (a * a + (m - n) ** 2) / (2 * b * b) - 0.5 for m, a, n, b in zip(mp.tolist(), sp.tolist(), mq.tolist(), sq.tolist()))
    assert obj.gaussian_kl(mp, sp, mq, sq).item() == pytest.approx(by_hand)
    g = torch.Generator().manual_seed(0)
    a = mp + sp * torch.randn(200_000, 2, generator=g, dtype=torch.float64)
    p, q = torch.distributions.Normal(mp, sp), torch.distributions.Normal(mq, sq)
    estimate = obj.kl_one_sample(p.log_prob(a).sum(-1), q.log_prob(a).sum(-1)).mean()
    assert estimate.item() == pytest.approx(by_hand, abs=0.02)
    assert obj.gaussian_kl(mp, sp, mp, sp).item() == pytest.approx(0.0, abs=1e-12)


def test_ppl_deterministic_kl_assumes_a_gaussian_at_the_action():
    a, mu, std = t(0.2, 0.4), t(0.0, 0.0), t(1.0, 1.0)
    assert obj.ppl_deterministic_kl(a, mu, std, 0.1).item() == pytest.approx(obj.gaussian_kl(a, t(0.1, 0.1), mu, std).item())


def test_bradley_terry_rwr_ppo_gae():
    assert obj.bradley_terry_loss(t(2.0), t(1.0)).item() == pytest.approx(-math.log(sig(1.0)))
    w = obj.rwr_weights(t(1.0, 2.0, 3.0), beta=0.5)
    expected = torch.exp(t(2.0, 4.0, 6.0))
    assert torch.allclose(w, expected / expected.sum()) and w.sum().item() == pytest.approx(1.0)
    # PPO: ratio 1.5 clipped at 1.2 for a positive advantage, unclipped 0.5 for a negative one (min keeps the worse)
    loss = obj.ppo_clipped_loss(t(math.log(1.5), math.log(0.5)), t(0.0, 0.0), t(2.0, -1.0), clip=0.2)
    assert torch.allclose(loss, t(-1.2 * 2.0, -(0.8 * -1.0)))
    # GAE by hand: gamma 0.9, lambda 0.5, episode ends after the second step
    r, v, d = t(1.0, 2.0), t(0.5, 1.0, 3.0), t(0.0, 1.0)
    d1 = 2.0 - 1.0
    d0 = 1.0 + 0.9 * 1.0 - 0.5
    adv, ret = obj.generalized_advantages(r, v, d, 0.9, 0.5)
    assert torch.allclose(adv, t(d0 + 0.9 * 0.5 * d1, d1)) and torch.allclose(ret, adv + v[:-1])


def pair_losses():
    """Each objective as a function of the preferred side's log-prob (scalar or steps)."""
    ref_w, ref_l, logp_l = t(-2.0, -1.0), t(-2.5, -3.0), t(-3.0, -2.0)
    steps_l = t(-1.0, -2.0, -0.5, -1.0).reshape(2, 2)
    kl = t(0.1, 0.2, 0.3, 0.4).reshape(2, 2)
    return {
        "dpo": (t(-1.5, -1.2), lambda x: obj.dpo_loss(x, logp_l, ref_w, ref_l, 0.3)),
        "dpop_in": (t(-2.5, -1.5), lambda x: obj.dpop_loss(x, logp_l, ref_w, ref_l, 0.3, 5.0, "inside")),
        "dpop_out": (t(-2.5, -1.5), lambda x: obj.dpop_loss(x, logp_l, ref_w, ref_l, 0.3, 0.5, "outside")),
        "cpl": (t(-1.0, -0.5, -2.0, -1.0).reshape(2, 2), lambda x: obj.cpl_loss(x, steps_l, 0.1, 0.5)),
        "cpl_bc": (t(-1.0, -0.5, -2.0, -1.0).reshape(2, 2), lambda x: obj.cpl_bc_loss(x, steps_l, 0.1, 1.0)),
        "ppl": (t(-1.0, -0.5, -2.0, -1.0).reshape(2, 2), lambda x: obj.ppl_loss(x, steps_l, kl, kl, 0.1, 0.99, 1)),
        "bt": (t(1.0, 2.0), lambda x: obj.bradley_terry_loss(x, t(1.5, 1.5))),
    }


@pytest.mark.parametrize("name", list(pair_losses()))
def test_finite_difference_gradients(name):
    x, f = pair_losses()[name]
    assert torch.autograd.gradcheck(lambda y: f(y).sum(), (x.clone().requires_grad_(),))


@pytest.mark.parametrize("name", list(pair_losses()))
def test_gradient_raises_the_preferred_side(name):
    x, f = pair_losses()[name]
    x = x.clone().requires_grad_()
    f(x).sum().backward()
    assert torch.all(x.grad <= 0) and torch.any(x.grad < 0), "descending the loss raises the preferred log-prob"


@pytest.mark.parametrize("name", list(pair_losses()))
def test_extreme_log_probabilities_stay_finite(name):
    x, f = pair_losses()[name]
    x = torch.full_like(x, -1e4).requires_grad_()
    loss = f(x)
    loss.sum().backward()
    assert loss.shape == (2,) and torch.all(torch.isfinite(loss)) and torch.all(torch.isfinite(x.grad))
    y = torch.full_like(x, 1e4)
    assert torch.all(torch.isfinite(f(y)))


def test_ppl_conservative_bias_by_hand():
    """lam = 1 is -log sigmoid(S_w - S_l); lam < 1 is softplus(-(S_w - lam S_l)), as CPL's bias."""
    logp_w, logp_l = torch.tensor([[-1.0, -2.0]]), torch.tensor([[-3.0, -1.0]])
    kl_w, kl_l = torch.tensor([[0.0, 0.5]]), torch.tensor([[0.0, 2.0]])
    alpha, gamma = 0.5, 0.9
    # horizon 1: S = alpha [(logp_0 - gamma kl_1) + gamma logp_1]
    S_w = alpha * ((-1.0 - 0.9 * 0.5) + 0.9 * -2.0)
    S_l = alpha * ((-3.0 - 0.9 * 2.0) + 0.9 * -1.0)
    plain = obj.ppl_loss(logp_w, logp_l, kl_w, kl_l, alpha, gamma, 1)
    biased = obj.ppl_loss(logp_w, logp_l, kl_w, kl_l, alpha, gamma, 1, contrastive_bias=0.5)
    assert plain.item() == pytest.approx(math.log1p(math.exp(-(S_w - S_l))), rel=1e-6)
    assert biased.item() == pytest.approx(math.log1p(math.exp(-(S_w - 0.5 * S_l))), rel=1e-6)


def test_ppl_pair_loss_and_deterministic_score_by_hand():
    # one step per segment: no look-ahead inside the segment, so S = alpha log pi
    la, lb = torch.tensor([[-1.0]]), torch.tensor([[-3.0]])
    zero = torch.zeros(1, 1)
    y = torch.tensor([0.75])
    expected = 0.75 * math.log1p(math.exp(-(-0.5 + 0.5 * 1.5))) + 0.25 * math.log1p(math.exp(-(-1.5 + 0.5 * 0.5)))
    assert obj.ppl_pair_loss(la, lb, zero, zero, y, 0.5, 0.9, 1, 0.5).item() == pytest.approx(expected)
    # L = 1: every step after the first counts twice
    logp = torch.tensor([[-1.0, -2.0, -4.0]])
    assert obj.ppl_deterministic_score(logp, 0.1, 0.5, 1).item() == pytest.approx(0.1 * (-1 + 2 * (0.5 * -2 + 0.25 * -4)))
