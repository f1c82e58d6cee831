"""PPL's exact KL: label moments against quadrature, the KL against closed forms and Monte Carlo, its gradient against
finite differences, and the property the study rests on: changing only the label changes the gradient."""

import math

import numpy as np
import pytest
import torch
from scipy import integrate
from scipy.stats import norm

from labcore.data import behaviour_labels as bl
from labcore.data.segment_data import SegmentPool
from labcore.learn import objectives as obj
from labcore.learn.pair_training import EpisodeTensors
from labcore.learn.segment_training import METHOD_DEFAULTS, SegmentTrainingConfig, check_labels, pair_batch_loss
from labcore.sim.models import GaussianMLPConfig, gaussian_cross_entropy_from_moments, policy_from_config


def test_uniform_and_squashed_moments_against_quadrature():
    assert bl.UNIFORM_MOMENTS["atanh"][1] == pytest.approx(integrate.quad(lambda a: 0.5 * math.atanh(a) ** 2, -1, 1)[0], rel=1e-9)
    assert bl.UNIFORM_MOMENTS["identity"][1] == pytest.approx(1 / 3)
    m, sd = np.array([1.3, -0.4]), 0.1
    e1, e2 = bl.squashed_gaussian_moments(m, sd, "identity")
    for k in range(2):
        pdf = lambda u: norm.pdf(u, m[k], sd)  # noqa: E731
        assert e1[k] == pytest.approx(integrate.quad(lambda u: math.tanh(u) * pdf(u), m[k] - 12 * sd, m[k] + 12 * sd)[0], abs=1e-12)
        assert e2[k] == pytest.approx(integrate.quad(lambda u: math.tanh(u) ** 2 * pdf(u), m[k] - 12 * sd, m[k] + 12 * sd)[0], abs=1e-12)
    a1, a2 = bl.squashed_gaussian_moments(m, sd, "atanh")
    assert np.allclose(a1, m) and np.allclose(a2, m**2 + sd**2)
    with pytest.raises(ValueError, match="phi"):
        bl.squashed_gaussian_moments(m, sd, "log")


def _truncated_policy_1d(centre: float, std: float):
    mass = norm.cdf((1 - centre) / std) - norm.cdf((-1 - centre) / std)
    return lambda a: norm.pdf(a, centre, std) / mass, mass


def test_exact_kl_of_a_mixture_label_from_a_truncated_policy_matches_quadrature():
    eps, m_e, sd = 0.3, 1.2, 0.1
    labels = bl.StepLabels(np.array([[m_e]]), None, np.array([eps]), sd)

    def mu(a):
        return eps * 0.5 + (1 - eps) * norm.pdf(math.atanh(a), m_e, sd) / (1 - a * a)

    centre, std = 0.4, 0.5
    pi, mass = _truncated_policy_1d(centre, std)
    peaks = [math.tanh(m_e - 8 * sd), math.tanh(m_e), math.tanh(m_e + 8 * sd)]
    kl = integrate.quad(lambda a: mu(a) * (math.log(mu(a)) - math.log(pi(a))), -1 + 1e-12, 1 - 1e-12, points=peaks, limit=500)[0]
    m1, m2 = bl.label_moments(labels, "identity")
    f = lambda x: torch.tensor(x, dtype=torch.float64).reshape(1, 1)  # noqa: E731
    cross = gaussian_cross_entropy_from_moments(f(centre), f(std), torch.as_tensor(m1), torch.as_tensor(m2)) + math.log(mass)
    neg, err = bl.label_neg_entropy(labels, "identity", samples=100_000)
    assert err[0] < 0.01
    assert float(obj.label_kl(cross, torch.as_tensor(neg))[0]) == pytest.approx(kl, abs=4 * err[0] + 1e-6)


def test_exact_kl_between_squashed_gaussians_is_the_gaussian_kl_of_their_pre_tanh_parts():
    sd = 0.1
    labels = bl.StepLabels(np.array([[0.7, -0.2]]), None, np.array([0.0]), sd)
    m1, m2 = bl.label_moments(labels, "atanh")
    neg, err = bl.label_neg_entropy(labels, "atanh", samples=50_000)
    assert neg[0] == pytest.approx(-2 * math.log(sd * math.sqrt(2 * math.pi * math.e)), abs=4 * err[0])
    mu_p, s_p = torch.tensor([[0.1, 0.3]], dtype=torch.float64), torch.tensor([[0.4, 0.6]], dtype=torch.float64)
    cross = gaussian_cross_entropy_from_moments(mu_p, s_p, torch.as_tensor(m1), torch.as_tensor(m2))
    exact_neg = -2 * math.log(sd * math.sqrt(2 * math.pi * math.e))
    closed = obj.gaussian_kl(torch.tensor([[0.7, -0.2]], dtype=torch.float64), torch.full((1, 2), sd, dtype=torch.float64), mu_p, s_p)
    assert float(cross[0]) + exact_neg == pytest.approx(float(closed[0]), rel=1e-12)


def test_monte_carlo_kl_with_fresh_label_samples_converges_to_the_exact_one():
    """Fresh samples a' ~ mu at every stored state, log mu(a') - log pi(a'), average: the estimate the exact KL replaces."""
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=3, act_dim=2, truncate=True, init_log_std=-0.7)).double()
    labels = bl.StepLabels(np.array([[1.5, -0.3], [0.2, 2.0]]), None, np.array([0.2, 0.6]), 0.1)
    obs = torch.randn(2, 3, dtype=torch.float64)
    mu = policy.mean(obs)
    m1, m2 = bl.label_moments(labels, "identity")
    neg, _ = bl.label_neg_entropy(labels, "identity", samples=20_000)
    exact = obj.label_kl(policy.label_cross_entropy(mu, torch.as_tensor(m1), torch.as_tensor(m2)), torch.as_tensor(neg))
    a = bl.sample_labels(labels, 200_000, np.random.default_rng(1))
    sample_kl = bl.label_log_density(labels, a) - policy.log_prob_given_mean(mu[:, None].expand(2, a.shape[1], 2), torch.as_tensor(a)).detach().numpy()
    mc, se = sample_kl.mean(-1), sample_kl.std(-1) / math.sqrt(a.shape[1])
    assert np.all(np.abs(mc - exact.detach().numpy()) < 4 * se + 0.01)
    # one sample per state has a variance far larger than the KL itself: why the study does not train on it
    assert np.all(sample_kl.std(-1) > 0.5 * exact.detach().numpy())


@pytest.mark.parametrize("bounded", ["truncate", "squash"])
def test_the_label_cross_entropy_gradient_matches_finite_differences(bounded):
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=3, act_dim=2, **{bounded: True}, init_log_std=-0.5)).double()
    m1 = torch.tensor([[0.3, -0.6], [0.9, 0.1]], dtype=torch.float64)
    m2 = m1**2 + 0.05
    assert torch.autograd.gradcheck(lambda mu: policy.label_cross_entropy(mu, m1, m2), (torch.randn(2, 2, dtype=torch.float64, requires_grad=True),))


@pytest.mark.parametrize("bounded", ["truncate", "squash"])
def test_a_dirac_label_gives_ppl_deterministic(bounded):
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=3, act_dim=2, **{bounded: True})).double()
    obs = torch.randn(4, 6, 3, dtype=torch.float64)
    actions = torch.tanh(torch.randn(4, 6, 2, dtype=torch.float64))
    mu = policy.mean(obs)
    logp = policy.log_prob_given_mean(mu, actions)
    phi = torch.atanh(actions) if bounded == "squash" else actions
    cross = policy.label_cross_entropy(mu, phi, phi**2)
    jacobian = -torch.log1p(-actions**2).sum(-1) if bounded == "squash" else torch.zeros_like(logp)
    assert torch.allclose(cross, -logp + jacobian)  # -g(phi(a)): the Dirac's log-density drops out like PPL-deterministic's
    exact = obj.ppl_score(logp, obj.ppl_kl_steps("exact", logp, cross_entropy_steps=cross, neg_entropy_steps=torch.zeros_like(logp)), 0.1, 0.99, 1)
    det = obj.ppl_score(logp, obj.ppl_kl_steps("deterministic", logp), 0.1, 0.99, 1)
    g_exact = torch.autograd.grad(exact.sum(), list(policy.mean_net.parameters()), retain_graph=True)
    g_det = torch.autograd.grad(det.sum(), list(policy.mean_net.parameters()))
    assert all(torch.allclose(a, b) for a, b in zip(g_exact, g_det))
    if bounded == "truncate":
        assert torch.allclose(exact, det)


def _one_pair_data(label_mean: torch.Tensor):
    """Two episodes of 8 steps with fixed states and actions; only the label moments come from ``label_mean``."""
    g = torch.Generator().manual_seed(3)
    obs = torch.randn(2, 8, 39, generator=g)
    actions = torch.tanh(torch.randn(2, 8, 4, generator=g))
    ones = torch.ones(2, 8)
    data = EpisodeTensors(obs, actions, ones, torch.zeros(2, 8, 4), torch.ones(2, 8, 4), torch.zeros(2, 8), behaviour_log_prob=-ones,
                          label_phi_mean=label_mean, label_phi_second=label_mean**2 + 0.1, label_neg_entropy=-ones, label_phi="identity")
    pool = SegmentPool(np.array([0, 1]), np.array([0, 0]), 8, np.zeros((2, 8)), np.array([1.0, 0.0]))
    return data, pool


def _pair_gradient(policy, data, pool, method):
    cfg = SegmentTrainingConfig(**METHOD_DEFAULTS[method])
    policy.zero_grad()
    pair_batch_loss(policy, data, pool, np.array([0]), np.array([1]), np.array([1.0]), cfg)["loss"].sum().backward()
    return torch.cat([p.grad.flatten() for p in policy.mean_net.parameters()])


def test_changing_only_the_label_changes_the_gradient():
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, truncate=True))
    data, pool = _one_pair_data(torch.zeros(2, 8, 4))
    other, _ = _one_pair_data(torch.full((2, 8, 4), 0.6))  # the same states and actions, another label
    g, h = _pair_gradient(policy, data, pool, "ppl"), _pair_gradient(policy, other, pool, "ppl")
    assert torch.nn.functional.cosine_similarity(g, h, dim=0) < 0.99, "the exact KL carries the label into the gradient's direction"
    for ablation in ("ppl_offset_only", "ppl_deterministic"):
        assert torch.equal(_pair_gradient(policy, data, pool, ablation), _pair_gradient(policy, other, pool, ablation)), \
            f"{ablation} reads no label moment"
    # the one-sample estimate: another log mu at the recorded actions rescales one pair's gradient, never turns it
    shifted = EpisodeTensors(**{**data.__dict__, "behaviour_log_prob": data.behaviour_log_prob * 3.0})
    a, b = _pair_gradient(policy, data, pool, "ppl_one_sample"), _pair_gradient(policy, shifted, pool, "ppl_one_sample")
    assert torch.nn.functional.cosine_similarity(a, b, dim=0) == pytest.approx(1.0, abs=1e-5)


def test_the_trainer_and_the_library_define_ppl_bc_alike():
    torch.manual_seed(0)
    policy = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, truncate=True))
    data, pool = _one_pair_data(torch.full((2, 8, 4), 0.2))
    cfg = SegmentTrainingConfig(**METHOD_DEFAULTS["ppl_bc"])
    trainer = pair_batch_loss(policy, data, pool, np.array([0]), np.array([1]), np.array([1.0]), cfg)["loss"]
    obs, actions = data.obs, data.actions
    mu = policy.mean(obs)
    logp = policy.log_prob_given_mean(mu, actions)
    kl = obj.label_kl(policy.label_cross_entropy(mu, data.label_phi_mean, data.label_phi_second), data.label_neg_entropy)
    library = obj.ppl_bc_loss(logp[:1], logp[1:], kl[:1], kl[1:], cfg.alpha, cfg.gamma, cfg.horizon, cfg.bc_weight)
    assert trainer.item() == pytest.approx(library.item(), rel=1e-6)


def test_methods_refuse_data_without_the_labels_they_need():
    policy = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, truncate=True))
    data, _ = _one_pair_data(torch.zeros(2, 8, 4))
    bare = EpisodeTensors(**{**data.__dict__, "label_phi_mean": None, "label_neg_entropy": None})
    with pytest.raises(ValueError, match="with_labels"):
        check_labels(policy, bare, "ppl")
    check_labels(policy, bare, "ppl_deterministic")
    squashed = policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, squash=True))
    with pytest.raises(ValueError, match="phi"):
        check_labels(squashed, data, "ppl_offset_only")
    with pytest.raises(ValueError, match="estimator"):
        obj.ppl_kl_steps("two_samples", torch.zeros(1, 2))


def test_labels_are_rebuilt_from_the_episodes_and_refused_for_other_policies(small_mixture_episodes):
    episodes, data = small_mixture_episodes
    labelled, error = bl.with_labels(data, episodes, "identity")
    again, _ = bl.with_labels(data, episodes, "identity")
    assert torch.equal(labelled.label_neg_entropy, again.label_neg_entropy), "the Monte-Carlo constant has a fixed seed"
    n = len(episodes[0])
    eps = float(episodes[0].policy_id.split("eps=")[1].split("/")[0])
    expert1, _ = bl.squashed_gaussian_moments(episodes[0].action_mean, 0.1, "identity")
    assert np.allclose(labelled.label_phi_mean[0, :n].numpy(), (1 - eps) * expert1, atol=1e-6), "the uniform part has mean 0"
    assert 0 < error < 0.5
    episodes[0].policy_id, saved = "scripted/bin-picking-v3/noise=0.1", episodes[0].policy_id
    try:
        with pytest.raises(ValueError, match="mixture"):
            bl.with_labels(data, episodes, "identity")
    finally:
        episodes[0].policy_id = saved


@pytest.fixture(scope="module")
def small_mixture_episodes():
    from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

    episodes = run_jobs(collection_jobs("metaworld/bin-picking-v3", 2, 0, max_episode_steps=30), [PolicySpec("mixture", 0.1, epsilon=0.3)],
                        workers=1, progress=False)
    return episodes, EpisodeTensors.from_episodes(episodes)
