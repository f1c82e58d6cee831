"""Notebook 07's pieces against hand-computed values: SAC's target and losses, PEBBLE's state entropy, reward
ensemble, disagreement and relabelling, online PPL/CPL's loss, and the runs' reproducibility."""

import math

import numpy as np
import pytest
import torch

from labcore.data.labels import Teacher
from labcore.online import sac
from labcore.online.common import SegmentStore, distinct_pairs, twin_groups_per_round, twin_pairs, uniform_pairs
from labcore.online.contrastive import OnlinePreferenceConfig, online_kl_steps, online_pair_loss, replay_start, run_online_preferences, train_on_pairs
from labcore.online.pebble import (PebbleConfig, PreferenceData, RewardEnsemble, RunningStd, disagreement, fit_reward_ensemble,
                            knn_state_entropy, run_pebble)


def test_soft_q_target_hand_value():
    # r + gamma (1 - d) (min(Q1', Q2') - alpha logp') = 1 + 0.9 * (2 - 0.5 * -1) = 3.25; a terminal step keeps only r
    y = sac.soft_q_target(torch.tensor([1.0, 1.0]), torch.tensor([0.0, 1.0]), torch.tensor([2.0, 2.0]), torch.tensor([3.0, 3.0]),
                          torch.tensor([-1.0, -1.0]), 0.5, 0.9)
    assert y.tolist() == pytest.approx([3.25, 1.0])


def test_critic_and_actor_losses_hand_values():
    q1, q2, target = torch.tensor([1.0, 2.0]), torch.tensor([0.0, 4.0]), torch.tensor([1.0, 1.0])
    assert sac.critic_loss(q1, q2, target).item() == pytest.approx((0 + 1) / 2 + (1 + 9) / 2)
    # mean(alpha logp - min(q1, q2)) = ((0.5 * -2 - 0) + (0.5 * -4 - 2)) / 2 = -2.5
    assert sac.actor_loss(torch.tensor([-2.0, -4.0]), q1, q2, 0.5).item() == pytest.approx(-2.5)


def test_temperature_loss_moves_alpha_towards_the_target_entropy():
    log_alpha = torch.tensor(math.log(0.2), requires_grad=True)
    log_prob = torch.tensor([1.0, 3.0])  # entropy estimate H = -2, below a target of -1: alpha must rise
    loss = sac.temperature_loss(log_alpha, log_prob, target_entropy=-1.0)
    loss.backward()
    assert loss.item() == pytest.approx(0.2 * (-2.0 + 1.0))
    assert log_alpha.grad.item() == pytest.approx(0.2 * (-2.0 + 1.0))  # d/dlog_alpha = alpha (H - H_target) < 0: gradient descent raises alpha


def test_squashed_log_prob_against_change_of_variables():
    mu, std, u = np.array([0.3, -1.0]), np.array([0.5, 0.2]), np.array([1.2, -0.4])
    expected = sum(-0.5 * ((u - mu) / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi) - np.log(1 - np.tanh(u) ** 2))
    got = sac.squashed_log_prob(*(torch.tensor(x, dtype=torch.float64) for x in (u, mu, std)))
    assert got.item() == pytest.approx(expected, rel=1e-10)
    # far in the tail tanh(u) rounds to 1 in float64, yet the stable form stays finite
    assert torch.isfinite(sac.squashed_log_prob(torch.tensor([30.0], dtype=torch.float64), torch.tensor([0.0], dtype=torch.float64), torch.tensor([1.0], dtype=torch.float64)))


def test_actor_log_prob_of_its_own_samples_matches_the_sample():
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(3, 2, (16,), (-5.0, 2.0))
    obs = torch.randn(5, 3)
    action, log_prob = actor.sample(obs, torch.Generator().manual_seed(1))
    assert torch.allclose(actor.log_prob(obs, action), log_prob, atol=1e-3)
    with pytest.raises(ValueError, match="obs_dim = 3"):
        actor.distribution(torch.zeros(2, 4))


def test_sac_update_changes_the_networks_and_keeps_targets_slow():
    rng = np.random.default_rng(0)
    buffer = sac.ReplayBuffer(3, 2, 64)
    for _ in range(64):
        buffer.add(rng.normal(size=3), rng.uniform(-1, 1, 2), 1.0, 1.0, rng.normal(size=3), False)
    agent = sac.SACAgent(3, 2, sac.SACConfig(hidden=(16, 16), batch_size=32, target_update_every=1, tau=0.5), seed=0)
    before = [p.detach().clone() for p in agent.critic_target.parameters()]
    out = agent.update(buffer.sample(32, rng))
    assert set(out) == {"critic_loss", "actor_loss", "alpha", "entropy"}
    after = list(agent.critic_target.parameters())
    online = list(agent.critic.parameters())
    # Polyak with tau 0.5: each target weight is halfway between its old value and the updated critic's
    assert all(torch.allclose(a, 0.5 * b + 0.5 * o) for a, b, o in zip(after, before, online))
    with pytest.raises(ValueError, match="full"):
        for _ in range(1):
            buffer.add(np.zeros(3), np.zeros(2), 0.0, 0.0, np.zeros(3), False)


def test_knn_state_entropy_on_a_hand_made_point_set():
    points = torch.tensor([[0.0], [1.0], [3.0], [6.0]])
    # nearest other point: 1, 1, 2, 3; second nearest: 3, 2, 3, 5
    assert knn_state_entropy(points, points, k=1).tolist() == [1.0, 1.0, 2.0, 3.0]
    assert knn_state_entropy(points, points, k=2).tolist() == [3.0, 2.0, 3.0, 5.0]
    assert knn_state_entropy(points, points, k=1, chunk=3).tolist() == [1.0, 1.0, 2.0, 3.0]  # chunked the same
    with pytest.raises(ValueError, match="k must lie"):
        knn_state_entropy(points, points, k=4)


def test_running_std_equals_the_std_of_everything_seen():
    rng = np.random.default_rng(0)
    batches = [rng.normal(3, 2, size=n) for n in (50, 7, 300)]
    stats = RunningStd()
    for b in batches:
        stats.update(torch.tensor(b))
    everything = np.concatenate(batches)
    assert stats.mean == pytest.approx(everything.mean(), rel=1e-4)
    assert stats.std == pytest.approx(everything.std(), rel=1e-4)


class _Linear(torch.nn.Module):
    """A reward member ``r(s, a) = w * s_0`` (for hand-computed disagreement)."""

    def __init__(self, w):
        super().__init__()
        self.w = w

    def forward(self, x):
        return self.w * x[..., :1]


def test_disagreement_and_relabelling_hand_values():
    ensemble = RewardEnsemble(1, 1, members=2, hidden=4)
    ensemble.members = torch.nn.ModuleList([_Linear(1.0), _Linear(-1.0)])
    obs_a, obs_b = np.array([[[1.0], [1.0]]]), np.array([[[0.0], [0.0]]])  # segments of 2 steps, s_0 = 1 vs 0
    acts = np.zeros((1, 2, 1))
    # member 1: sum r(a) - sum r(b) = 2 -> P = sigmoid(2); member 2: -2 -> sigmoid(-2); std of the two = |sigmoid(2) - 0.5|
    p = 1 / (1 + math.exp(-2))
    assert disagreement(ensemble, obs_a, acts, obs_b, acts)[0] == pytest.approx(p - 0.5)
    assert disagreement(ensemble, obs_a, acts, obs_a, acts)[0] == pytest.approx(0.0)
    buffer = sac.ReplayBuffer(1, 1, 5)
    for s in range(5):
        buffer.add([s], [0.0], -9.0, 0.0, [s], False)
    ensemble.members = torch.nn.ModuleList([_Linear(1.0), _Linear(3.0)])
    buffer.relabel(ensemble.mean_reward, chunk=2)
    assert buffer.reward.tolist() == pytest.approx([2.0 * s for s in range(5)])  # every transition: mean of s and 3 s


def test_reward_ensemble_learns_a_hand_made_preference():
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    obs = rng.normal(size=(200, 2, 5, 2))
    y = (obs[:, 0, :, 0].sum(-1) > obs[:, 1, :, 0].sum(-1)).astype(float)  # the teacher likes a large first coordinate
    data = PreferenceData()
    data.extend(obs[:, 0], np.zeros((200, 5, 1)), obs[:, 1], np.zeros((200, 5, 1)), y)
    ensemble = RewardEnsemble(2, 1, members=2, hidden=32)
    accuracy = fit_reward_ensemble(ensemble, torch.optim.Adam(ensemble.parameters(), lr=3e-3), data, epochs=100, batch_size=64, rng=rng)
    assert accuracy > 0.9
    r = ensemble.mean_reward(np.array([[2.0, 0.0], [-2.0, 0.0]]), np.zeros((2, 1)))
    assert r[0] > r[1]


def test_segment_store_and_query_pairs():
    store = SegmentStore(length=4)
    T = 10
    added = store.add_episode(np.arange(T)[:, None], np.zeros((T, 1)), np.arange(T, dtype=float), -np.ones(T), round_index=3)
    assert added == 2 and store.true_rewards[1].tolist() == [4, 5, 6, 7]  # the 2-step tail is dropped
    assert store.indices("latest", 3).tolist() == [0, 1] and store.indices("latest", 4).tolist() == []
    pairs = uniform_pairs(np.arange(3), 500, np.random.default_rng(0))
    assert (pairs[:, 0] != pairs[:, 1]).all() and set(np.unique(pairs)) == {0, 1, 2}
    with pytest.raises(ValueError, match="one entry per step"):
        store.add_episode(np.zeros((3, 1)), np.zeros((4, 1)), np.zeros(4), np.zeros(4), 0)


def test_twin_pairs_compare_the_same_slot_of_twin_episodes():
    store = SegmentStore(length=2)
    for episode in range(4):  # twins (0, 1) and (2, 3); three slots each
        store.add_episode(np.zeros((6, 1)), np.zeros((6, 1)), np.zeros(6), np.zeros(6), round_index=0, episode_index=episode)
    store.add_episode(np.zeros((6, 1)), np.zeros((6, 1)), np.zeros(6), np.zeros(6), round_index=1, episode_index=4)
    pairs = twin_pairs(store, 0, 400, np.random.default_rng(0))
    episode, slot = np.asarray(store.episode), np.asarray(store.slot)
    assert (episode[pairs[:, 0]] // 2 == episode[pairs[:, 1]] // 2).all() and (episode[pairs[:, 0]] != episode[pairs[:, 1]]).all()
    assert (slot[pairs[:, 0]] == slot[pairs[:, 1]]).all()
    assert len({tuple(sorted(p)) for p in pairs.tolist()}) == 6 and 0.3 < (episode[pairs[:, 0]] % 2).mean() < 0.7  # both orders
    with pytest.raises(ValueError, match="no twin segments"):
        twin_pairs(store, 1, 5, np.random.default_rng(0))  # round 1 has one episode only
    with pytest.raises(ValueError, match="must be even"):
        OnlinePreferenceConfig(episodes_per_round=3)


def test_twin_episodes_start_in_the_same_state():
    from labcore.online.common import GoalEnvironments
    from labcore.online.contrastive import collect_episode

    envs = GoalEnvironments("metaworld/reach-v3", 20)
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(envs.observation_size, envs.action_size, (16,), (-5.0, 2.0))
    rng = np.random.default_rng(0)
    first, twin, other = (collect_episode(envs, actor, situation, 0, rng) for situation in (3, 3, 4))
    assert np.array_equal(first[0][0], twin[0][0]) and not np.array_equal(first[0][0], other[0][0])
    assert not np.array_equal(first[1], twin[1])  # the twins act with different noise


def test_online_ppl_and_cpl_losses_hand_values():
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(1, 1, (8,), (-5.0, 2.0))
    cfg = OnlinePreferenceConfig(alpha=0.1, gamma=0.5, contrastive_bias=0.5, lookahead=1, segment=2, max_episode_steps=2)
    batch = {"obs_a": torch.tensor([[[0.1], [0.2]]]), "act_a": torch.tensor([[[0.3], [-0.2]]]), "label_a": torch.tensor([[-0.5, -0.7]]),
             "obs_b": torch.tensor([[[0.4], [-0.3]]]), "act_b": torch.tensor([[[0.0], [0.6]]]), "label_b": torch.tensor([[-0.2, -0.9]]),
             "y": torch.tensor([1.0])}
    with torch.no_grad():
        la, lb = actor.log_prob(batch["obs_a"], batch["act_a"])[0].tolist(), actor.log_prob(batch["obs_b"], batch["act_b"])[0].tolist()

    def ppl_score(logp, label):  # sum_t gamma^t alpha (logp_t - sum_{k>=1} gamma^k (label_{t+k} - logp_{t+k})), two steps
        return 0.1 * ((logp[0] - 0.5 * (label[1] - logp[1])) + 0.5 * logp[1])

    s_a, s_b = ppl_score(la, [-0.5, -0.7]), ppl_score(lb, [-0.2, -0.9])
    assert online_pair_loss("ppl", actor, batch, cfg).item() == pytest.approx(math.log1p(math.exp(-(s_a - 0.5 * s_b))), rel=1e-5)
    c_a, c_b = 0.1 * sum(la), 0.1 * sum(lb)
    assert online_pair_loss("cpl", actor, batch, cfg).item() == pytest.approx(math.log1p(math.exp(-(c_a - 0.5 * c_b))), rel=1e-5)
    with pytest.raises(ValueError, match="online method"):
        online_pair_loss("dpo", actor, batch, cfg)


def test_online_ppls_exact_kl_is_the_squashed_gaussians_kl_by_monte_carlo():
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(3, 2, (8,), (-5.0, 2.0))
    obs = torch.randn(1, 1, 3)
    label_mean, label_std = torch.tensor([[[0.4, -0.8]]]), torch.tensor([[[0.3, 0.6]]])
    with torch.no_grad():
        exact = online_kl_steps(actor, obs, label_mean, label_std).item()
        mu, std = actor.distribution(obs[0])
        # KL(mu || pi) = E_{a ~ mu}[log mu(a) - log pi(a)] over squashed samples a = tanh(u), u ~ N(label)
        u = label_mean[0] + label_std[0] * torch.randn(200_000, 2, dtype=torch.float64).float()
        log_mu = sac.squashed_log_prob(u, label_mean[0], label_std[0])
        log_pi = sac.squashed_log_prob(u, mu, std)
        mc = (log_mu - log_pi).double()
    assert abs(exact - mc.mean().item()) < 4 * mc.std().item() / math.sqrt(len(mc)) + 1e-4


def _pair_batch_with_label(label_mean_a):
    return {"obs_a": torch.tensor([[[0.1], [0.2], [0.3]]]), "act_a": torch.tensor([[[0.3], [-0.2], [0.1]]]), "label_a": torch.tensor([[-0.5, -0.7, -0.6]]),
            "label_mean_a": label_mean_a, "label_std_a": torch.full((1, 3, 1), 0.4),
            "obs_b": torch.tensor([[[0.4], [-0.3], [0.0]]]), "act_b": torch.tensor([[[0.0], [0.6], [-0.5]]]), "label_b": torch.tensor([[-0.2, -0.9, -0.4]]),
            "label_mean_b": torch.tensor([[[0.0], [0.5], [-0.4]]]), "label_std_b": torch.full((1, 3, 1), 0.4), "y": torch.tensor([1.0])}


def test_changing_only_the_label_changes_online_ppls_gradient_with_the_exact_kl_and_never_with_the_one_sample():
    def gradient(kl, label_mean_a):
        torch.manual_seed(0)
        actor = sac.SquashedGaussianActor(1, 1, (8,), (-5.0, 2.0))
        cfg = OnlinePreferenceConfig(segment=3, max_episode_steps=3, lookahead=2, kl=kl)
        actor.zero_grad()
        online_pair_loss("ppl", actor, _pair_batch_with_label(label_mean_a), cfg).backward()
        return torch.cat([q.grad.flatten() for q in actor.parameters()])

    label, other = torch.tensor([[[0.2], [0.1], [-0.3]]]), torch.tensor([[[-0.6], [0.9], [0.4]]])
    exact, exact_other = gradient("exact", label), gradient("exact", other)
    assert torch.linalg.norm(exact - exact_other) > 1e-3 * torch.linalg.norm(exact), "the label's mean moves the gradient"
    # the one-sample estimate reads only the recorded action's log-density: the label's mean never reaches it
    assert torch.equal(gradient("one_sample", label), gradient("one_sample", other))
    with pytest.raises(ValueError, match="label as a distribution"):
        gradient("exact", torch.full((1, 3, 1), float("nan")))
    with pytest.raises(ValueError, match="kl must be one of"):
        OnlinePreferenceConfig(kl="mc")


def test_distinct_queries_never_ask_a_pair_twice():
    store = SegmentStore(length=2)
    for episode in range(4):  # twins (0, 1) and (2, 3), three slots each: six twin groups
        store.add_episode(np.zeros((6, 1)), np.zeros((6, 1)), np.zeros(6), np.zeros(6), round_index=0, episode_index=episode)
    pairs = twin_pairs(store, 0, 6, np.random.default_rng(0), distinct=True)
    assert len({tuple(sorted(p)) for p in pairs.tolist()}) == 6
    with pytest.raises(ValueError, match="6 twin groups"):
        twin_pairs(store, 0, 7, np.random.default_rng(0), distinct=True)
    assert twin_groups_per_round(episodes_per_round=4, max_episode_steps=6, segment=2) == 6
    with pytest.raises(ValueError, match="twin groups"):
        OnlinePreferenceConfig(episodes_per_round=10, max_episode_steps=150, segment=50, queries_per_round=16, distinct_queries=True)
    asked: set = set()
    first = distinct_pairs(np.arange(5), 6, np.random.default_rng(1), asked)
    second = distinct_pairs(np.arange(5), 4, np.random.default_rng(2), asked)
    every = {tuple(sorted(p)) for p in np.concatenate([first, second]).tolist()}
    assert len(every) == 10 and (first[:, 0] != first[:, 1]).all(), "all ten pairs of five segments, each once"
    with pytest.raises(ValueError, match="0 pairs not yet asked"):
        distinct_pairs(np.arange(5), 1, np.random.default_rng(3), asked)


def test_the_replay_window_trains_on_the_latest_answered_pairs_only():
    assert replay_start(10, 3) == 7 and replay_start(10, 0) == 0 and replay_start(2, 5) == 0
    store = SegmentStore(length=2)
    bad = np.full((2, 1), np.nan)  # a pair drawn from these segments makes the loss NaN
    for obs in (bad, bad, np.zeros((2, 1)), np.ones((2, 1))):
        store.add_segment(obs, np.zeros((2, 1)), np.zeros(2), np.zeros(2), label_mean=np.zeros((2, 1)), label_std=np.ones((2, 1)))
    torch.manual_seed(0)
    actor = sac.SquashedGaussianActor(1, 1, (8,), (-5.0, 2.0))
    pairs, y = np.array([[0, 1], [2, 3]]), np.array([1.0, 0.0])
    cfg = OnlinePreferenceConfig(segment=2, max_episode_steps=2, batch_size=4, replay_window=1, kl="exact")
    losses = train_on_pairs("ppl", actor, torch.optim.Adam(actor.parameters()), store, pairs, y, 20, cfg, np.random.default_rng(0))
    assert np.isfinite(losses).all()
    everything = OnlinePreferenceConfig(segment=2, max_episode_steps=2, batch_size=4, kl="exact")
    assert np.isnan(train_on_pairs("ppl", actor, torch.optim.Adam(actor.parameters()), store, pairs, y, 20, everything, np.random.default_rng(0))).any()


def test_an_online_run_with_the_new_choices_counts_distinct_queries_and_updates_per_step():
    cfg = OnlinePreferenceConfig(total_steps=160, max_episode_steps=40, episodes_per_round=2, segment=10, max_feedback=8, queries_per_round=4,
                                 updates_per_step=0.05, batch_size=8, hidden=(16,), eval_every=160, eval_episodes=1, kl="exact",
                                 distinct_queries=True, replay_window=6, lookahead=10)
    run = run_online_preferences("ppl", "dmc/point_mass-easy", cfg, Teacher(), seed=5)
    assert run.queries == 8 and run.notes["distinct_queries"] == 8  # two rounds of 2 x 40 steps, 4 distinct twin queries each
    assert run.curve.distinct_queries == [0, 8], "the curve counts the distinct pairs asked by each evaluation"
    assert run.updates == 2 * 4, "0.05 updates per step of a round's 80 steps"


def test_pebbles_query_pool_is_a_fifo_of_the_last_finished_episodes():
    from labcore.online.pebble import _query_pairs, query_pool

    bounds = [(0, 10), (10, 20), (20, 30), (30, 40), (40, 50)]
    assert query_pool(bounds, 2) == [(30, 40), (40, 50)] and query_pool(bounds, 0) == bounds and query_pool(bounds, 9) == bounds
    starts = _query_pairs(query_pool(bounds, 2), 4, 500, np.random.default_rng(0))
    assert starts.min() >= 30 and starts.max() <= 46 and {int(s) // 10 for s in starts.ravel()} == {3, 4}
    with pytest.raises(ValueError, match="query_pool_episodes"):
        PebbleConfig(query_pool_episodes=-1)


class _CountingAdam(torch.optim.Adam):
    steps = 0

    def step(self, closure=None):
        type(self).steps += 1
        return super().step(closure)


@pytest.mark.parametrize("separable", [True, False])
def test_the_reward_fit_stops_above_97_percent_or_after_its_passes(separable):
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 2, 5, 2))
    y = (obs[:, 0, :, 0].sum(-1) > obs[:, 1, :, 0].sum(-1)).astype(float)
    if not separable:  # every query asked twice with opposite answers: no reward gets more than half of them right
        obs, y = np.concatenate([obs, obs]), np.concatenate([y, 1 - y])
    data = PreferenceData()
    data.extend(obs[:, 0], np.zeros((len(y), 5, 1)), obs[:, 1], np.zeros((len(y), 5, 1)), y)
    torch.manual_seed(0)
    ensemble = RewardEnsemble(2, 1, members=2, hidden=32)
    _CountingAdam.steps = 0
    passes = 200 if separable else 10
    accuracy = fit_reward_ensemble(ensemble, _CountingAdam(ensemble.parameters(), lr=3e-3), data, epochs=passes, batch_size=16, rng=rng)
    per_pass = -(-len(y) // 16)  # one step per minibatch of a pass
    if separable:
        assert accuracy > 0.97 and _CountingAdam.steps % per_pass == 0 and _CountingAdam.steps < passes * per_pass, "stopped early"
    else:
        assert accuracy <= 0.97 and _CountingAdam.steps == passes * per_pass, "all its passes"


def test_sac_can_start_from_b_prefs_orthogonal_initialisation():
    agent = sac.SACAgent(6, 2, sac.SACConfig(hidden=(32, 32), orthogonal_init=True), seed=0)
    first = agent.actor.trunk[0]
    # 32 rows in 6 dimensions: the columns are orthonormal
    assert torch.allclose(first.weight.T @ first.weight, torch.eye(6), atol=1e-5) and torch.all(first.bias == 0)
    assert all(torch.all(m.bias == 0) for m in agent.critic.modules() if isinstance(m, torch.nn.Linear))
    plain = sac.SACAgent(6, 2, sac.SACConfig(hidden=(32, 32)), seed=0)
    assert not torch.all(plain.actor.trunk[0].bias == 0)


TINY_PEBBLE = PebbleConfig(total_steps=260, max_episode_steps=40, seed_steps=60, unsup_steps=60, interact_every=60, max_feedback=30,
                           queries_per_session=10, segment=10, reward_epochs=3, reset_updates=5, eval_every=130, eval_episodes=1,
                           sac=sac.SACConfig(hidden=(16, 16), batch_size=16))
TINY_ONLINE = OnlinePreferenceConfig(total_steps=240, max_episode_steps=40, episodes_per_round=2, segment=10, max_feedback=30,
                                     queries_per_round=10, updates_per_round=3, batch_size=8, hidden=(16,), eval_every=120, eval_episodes=1)


def test_pebble_run_is_reproducible_and_spends_its_budget():
    runs = [run_pebble("dmc/point_mass-easy", TINY_PEBBLE, Teacher(), seed=3) for _ in range(2)]
    assert runs[0].curve.to_dict() | {"wall_s": 0} == runs[1].curve.to_dict() | {"wall_s": 0}
    assert runs[0].queries == 30 and runs[0].curve.env_steps == [0, 130, 260]
    distinct = runs[0].curve.distinct_queries
    assert len(distinct) == 3 and distinct[0] == 0 and distinct == sorted(distinct) and distinct[-1] == runs[0].notes["distinct_queries"] <= 30
    # as B-Pref: one update per step after the random phase except at steps seed_steps and seed_steps + unsup_steps,
    # plus the reset updates at the second of those
    assert runs[0].updates == (260 - 60 - 2) + 5


@pytest.mark.parametrize("method", ["ppl", "cpl"])
def test_online_run_is_reproducible(method):
    runs = [run_online_preferences(method, "dmc/point_mass-easy", TINY_ONLINE, Teacher(), seed=5) for _ in range(2)]
    strip = [r.curve.to_dict() | {"wall_s": 0} for r in runs]
    assert strip[0] == strip[1]
    # rounds of 2 x 40 steps: 3 rounds, 10 queries and 3 updates each; evaluated at the start and after the rounds that cross 120, 240
    assert runs[0].queries == 30 and runs[0].curve.env_steps == [0, 160, 240] and runs[0].updates == 3 * 3


def _record(method, seed, successes, returns=(1.0, 2.0)):
    return {"method": method, "env_id": "metaworld/reach-v3", "seed": seed, "final_successes": list(successes), "wall_s": 1.0,
            "queries": 10, "curve": {"env_steps": [0, 10], "queries": [0, 10], "success": [0.0, float(np.mean(successes))],
                                     "mean_return": list(returns), "wall_s": [0.0, 1.0]}}


def test_summary_pools_seeds_and_compares_with_newcombe():
    from labcore.sim.rollouts import difference_interval, wilson_interval
    from labcore.studies.equal_feedback import summarise

    records = [_record("ppl", 0, [True, True, False, True]), _record("ppl", 1, [True, False, True, True], (3.0, 6.0)),
               _record("pebble", 0, [False] * 4), _record("pebble", 1, [True, False, False, False])]
    out = summarise(records)["metaworld/reach-v3"]
    ppl = out["methods"]["ppl"]
    assert ppl["success_rate"] == 6 / 8 and ppl["ci95"] == wilson_interval(6, 8)
    assert ppl["final_return_mean"] == 4.0 and ppl["start_return_mean"] == 2.0 and ppl["seeds"] == [0, 1]
    assert out["comparisons"]["ppl_minus_pebble"] == difference_interval(ppl, out["methods"]["pebble"])
    assert out["comparisons"]["ppl_minus_pebble"][0] == pytest.approx(6 / 8 - 1 / 8)


def test_study_cells_round_trip_and_merge_names_missing_cells():
    from labcore.studies.equal_feedback import ONLINE_SCALES, _config_record, _job_from_record, cells, jobs_for, merge

    for job in jobs_for(ONLINE_SCALES["paper"]):
        assert _job_from_record(_config_record(job)) == job  # a cell rebuilds exactly the run it names
    grid = cells("smoke")
    assert len(grid) == 3 * 2 and len({c.key for c in grid}) == 6
    with pytest.raises(ValueError, match="missing 6 cells"):
        merge("smoke", {})
    records = {c.key: _record(c.config["method"], c.config["seed"], [True, False]) for c in grid}
    merged = merge("smoke", records)
    assert set(merged["tasks"]["metaworld/reach-v3"]["methods"]) == {"pebble", "ppl", "cpl"} and merged["total_s"] == 6.0


def test_partial_merge_says_what_is_missing_and_cells_can_be_selected():
    from labcore.studies.equal_feedback import cells, merge, select_cells

    grid = cells("smoke")
    chosen = select_cells(grid, tasks=["reach-v3"], methods=["ppl", "cpl"], seeds=[1])
    assert [c.key for c in chosen] == ["metaworld/reach-v3/ppl/seed1", "metaworld/reach-v3/cpl/seed1"]
    assert select_cells(grid, tasks=["metaworld/reach-v3"]) == grid
    with pytest.raises(ValueError, match="no method 'dpo'"):
        select_cells(grid, methods=["dpo"])
    with pytest.raises(ValueError, match="no task 'door-open-v3'"):
        select_cells(grid, tasks=["door-open-v3"])
    with pytest.raises(ValueError, match="no finished cell"):
        merge("smoke", {}, partial=True)
    records = {c.key: _record(c.config["method"], c.config["seed"], [True, False]) for c in chosen}
    with pytest.raises(ValueError, match="missing 4 cells"):
        merge("smoke", records)
    merged = merge("smoke", records, partial=True)
    assert merged["complete"] is False and merged["cells_done"] == 2 and merged["cells_planned"] == 6
    assert set(merged["missing_cells"]) == {c.key for c in grid} - set(records)
    assert set(merged["tasks"]["metaworld/reach-v3"]["methods"]) == {"ppl", "cpl"}
    assert merge("smoke", {c.key: _record(c.config["method"], c.config["seed"], [True]) for c in grid})["complete"] is True


def test_curve_callback_logs_every_new_point_once():
    from labcore.online.common import Evaluation, LearningCurve
    from labcore.studies.equal_feedback import curve_to_rerun

    calls = []
    log = curve_to_rerun(lambda step, metrics: calls.append((step, metrics)), "ppl")
    curve = LearningCurve()
    for steps in (0, 100):
        curve.add(steps, steps // 10, Evaluation(success=steps / 200, mean_return=float(steps), successes=()), 0.0)
    log(curve)   # the first callback also sends the evaluation made before any callback
    curve.add(200, 20, Evaluation(success=1.0, mean_return=200.0, successes=()), 0.0)
    log(curve)
    assert [c[0] for c in calls] == [0, 100, 200]
    assert calls[1][1] == {"ppl_success": 0.5, "ppl_return": 100.0, "ppl_queries": 10}


def test_segments_of_pairs_cut_the_named_windows():
    from types import SimpleNamespace

    from labcore.data.labels import SegmentPairs
    from labcore.online.common import segments_of_pairs

    episodes = [SimpleNamespace(observations=np.arange(11.0)[:, None] + 100 * e, actions=np.arange(10.0)[:, None], rewards=np.arange(10.0) + e,
                                log_prob=-np.arange(10.0)) for e in range(2)]
    pairs = SegmentPairs(episode=np.array([[0, 1]]), start=np.array([[2, 5]]), length=3, rewards=np.zeros((1, 2, 3)))
    store, index = segments_of_pairs(episodes, pairs)
    assert index.tolist() == [[0, 1]]
    assert store.obs[0][:, 0].tolist() == [2, 3, 4] and store.obs[1][:, 0].tolist() == [105, 106, 107]
    assert store.true_rewards[1].tolist() == [6, 7, 8] and store.behaviour_log_prob[0].tolist() == [-2, -3, -4]


def test_a_sweep_cell_keeps_its_curve_in_rerun_and_its_final_actor(tmp_path):
    from labcore.studies.equal_feedback import cell_actor, cells
    from labcore.sweep.runner import Sweep, run_sweep
    from labcore.viz.rerun_metrics import read_scalar_series

    cell = next(c for c in cells("smoke") if c.key == "metaworld/reach-v3/ppl/seed0")
    assert run_sweep([cell], tmp_path, progress=False).complete
    sweep = Sweep([cell], tmp_path)
    record = sweep.record(cell.key)
    logged = read_scalar_series(sweep.artefact_dir(cell) / "curve.rrd")
    assert logged["online/ppl_success"] == list(zip(record["curve"]["env_steps"], record["curve"]["success"]))
    assert [q for _, q in logged["online/ppl_queries"]] == record["curve"]["queries"]
    from labcore.online.common import GoalEnvironments, evaluate_actor
    from labcore.studies.equal_feedback import _job_from_record

    job = _job_from_record(cell.config)
    actor = cell_actor(tmp_path, cell.key, profile="smoke")
    again = evaluate_actor(GoalEnvironments(job.env_id, job.config.max_episode_steps), actor, job.config.eval_episodes, job.seed)
    # the saved actor is the run's final one: evaluated again, it gives the run's final evaluation exactly
    assert list(again.successes) == record["final_successes"] and again.mean_return == record["curve"]["mean_return"][-1]
    with pytest.raises(FileNotFoundError, match="sweep online"):
        cell_actor(tmp_path, "metaworld/reach-v3/cpl/seed0", profile="smoke")


def test_runs_in_workers_stream_every_evaluation_back_as_it_happens():
    from labcore.studies.equal_feedback import ONLINE_SCALES, curve_names, jobs_for, run_online_jobs

    jobs = [j for j in jobs_for(ONLINE_SCALES["smoke"]) if j.method in ("ppl", "cpl") and j.seed == 0]
    received = []
    runs = run_online_jobs(jobs, workers=2, curves=lambda steps, metrics: received.append((steps, metrics)))
    assert set(curve_names(jobs)) == {name for _, metrics in received for name in metrics}
    for run in runs:
        prefix = f"{run.method}_seed{run.seed}"
        points = [(steps, m[f"{prefix}_success"], m[f"{prefix}_queries"]) for steps, m in received if f"{prefix}_success" in m]
        assert points == list(zip(run.curve.env_steps, run.curve.success, run.curve.queries))  # each point once, in order


def test_the_online_sweep_command_runs_a_part_and_merges_it_marked_incomplete(tmp_path, capsys):
    import json

    from labcore.__main__ import main

    part = ["sweep", "online", "--profile", "smoke", "--out", str(tmp_path / "run"), "--methods", "cpl", "--training-seeds", "1"]
    assert main(part + ["--merged", str(tmp_path / "online.json")]) == 1   # a merge of 1 of 6 cells needs --partial
    assert "5 still to run" in capsys.readouterr().out and not (tmp_path / "online.json").exists()
    assert main(part + ["--merged", str(tmp_path / "online.json"), "--partial"]) == 0
    assert "1 already done (skipped), 0 to run" in capsys.readouterr().out
    merged = json.loads((tmp_path / "online.json").read_text())
    assert merged["complete"] is False and merged["cells_done"] == 1 and len(merged["missing_cells"]) == 5
    assert merged["continue_with"].startswith("python -m labcore sweep online --profile smoke --out ")
    assert list(merged["tasks"]["metaworld/reach-v3"]["methods"]) == ["cpl"]
    everything = ["sweep", "online", "--profile", "smoke", "--out", str(tmp_path / "run")]
    assert main(everything + ["--merged", str(tmp_path / "online.json"), "--partial"]) == 0   # merges, starts nothing
    assert "0 to run" in capsys.readouterr().out and len(list((tmp_path / "run" / "cells").iterdir())) == 1


def _committed_cells_current(scale: str, folder: str) -> int:
    """Assert that every cell file committed under ``RESULTS_DIR / folder`` is a current cell of ``scale``; return how many."""
    from pathlib import Path

    from labcore.core.paths import RESULTS_DIR
    from labcore.studies.equal_feedback import cells
    from labcore.sweep.runner import Sweep

    grid = cells(scale)
    sweep = Sweep(grid, RESULTS_DIR / folder)
    committed = {p.name for p in Path(RESULTS_DIR / folder / "cells").glob("*.json")}
    current = {Path(sweep.path(c)).name for c in grid if sweep.record(c.key) is not None}
    assert committed and current == committed, f"stale: {sorted(committed - current)}"
    return len(committed)


def test_every_committed_online_cell_is_current_after_config_fields_were_added():
    import json

    from labcore.core.paths import RESULTS_DIR
    from labcore.studies.equal_feedback import PAPER_RECONSTRUCTION, budget_problems

    _committed_cells_current("paper-reconstruction", "online_study")  # the five cells of the study's first protocol
    assert budget_problems(json.loads((RESULTS_DIR / "online_paper.json").read_text()), PAPER_RECONSTRUCTION) == []


def test_the_online_learning_benchmarks_verdict_by_hand():
    from labcore.benchmarks.online_learns import parse_overrides, verdict

    v = verdict([100.0, 110.0, 90.0], [200.0, 230.0, 180.0])  # rises 100, 120, 90: mean 103.3, sd 15.3; noise sd(start) = 10
    assert v["rise_by_seed"] == [100.0, 120.0, 90.0] and v["seed_noise"] == pytest.approx(10.0)
    half = 4.302653 * np.std([100, 120, 90], ddof=1) / np.sqrt(3)
    assert v["rise_ci95"] == pytest.approx([310 / 3 - half, 310 / 3 + half], rel=1e-5) and v["learns"]
    assert not verdict([100.0, 110.0, 90.0], [200.0, 105.0, 180.0])["learns"]  # one seed falls
    assert not verdict([100.0, 160.0, 40.0], [110.0, 175.0, 50.0])["learns"]  # rises of 10-15 inside a start spread of 60
    assert parse_overrides(["kl=exact", "replay_window=300", "lookahead=50"]) == {"kl": "exact", "replay_window": 300, "lookahead": 50}
    with pytest.raises(ValueError, match="field=value"):
        parse_overrides(["kl"])


def test_pebble_speed_phase_rates_from_hand_made_time_stamps():
    from labcore.benchmarks.pebble_speed import phase_rates

    # 2 random steps of 0.1 s, 3 unsupervised steps of 0.5 s, 4 learned-reward steps of 1 s
    stamps = np.cumsum([0.0, 0.1, 0.1, 0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0])
    rates = phase_rates(list(stamps), seed_steps=2, unsup_steps=3)
    assert rates == pytest.approx({"random": 10.0, "unsupervised": 2.0, "learned_reward": 1.0})
    assert set(phase_rates(list(stamps), seed_steps=2, unsup_steps=0)) == {"random", "learned_reward"}, "an empty phase has no rate"


def test_bpref_metaworld_settings_are_the_scripts_values():
    """B-Pref's ``scripts/<task>/<budget>/oracle/run_PEBBLE.sh`` flags, read by hand (see ``BPREF_METAWORLD``'s docstring)."""
    from labcore.online.pebble import BPREF_METAWORLD

    c = BPREF_METAWORLD
    assert (c.max_episode_steps, c.seed_steps, c.unsup_steps, c.interact_every, c.queries_per_session, c.reward_epochs) == (500, 1000, 9000, 5000, 50, 10)
    assert (c.query_pool_episodes, c.ensemble_size, c.large_batch, c.segment, c.reset_updates, c.reward_lr) == (100, 3, 10, 50, 100, 3e-4)
    assert (c.sac.hidden, c.sac.batch_size, c.sac.actor_lr, c.sac.critic_lr, c.sac.alpha_lr, c.sac.orthogonal_init) == ((256, 256, 256), 512, 3e-4, 3e-4, 1e-4, True)


def test_the_paper_scale_runs_pebble_as_bpref_and_spends_both_budgets_on_every_task():
    from labcore.online.common import twin_groups_per_round
    from labcore.online.pebble import BPREF_METAWORLD
    from labcore.studies.equal_feedback import EARLIER_SCALES, ONLINE_SCALES, cells, jobs_for, online_scale

    scale = ONLINE_SCALES["paper"]
    jobs = jobs_for(scale)
    assert len(jobs) == 27 and len({(j.method, j.env_id, j.seed) for j in jobs}) == 27
    for job in jobs:
        c = job.config
        length = 1000 if job.env_id.startswith("dmc/") else 500   # each task's own time limit
        assert c.max_episode_steps == length and (c.total_steps, c.max_feedback) == (200_000, 2000)
        if job.method == "pebble":
            assert (c.sac, c.query_pool_episodes, c.reward_epochs, c.unsup_steps) == (BPREF_METAWORLD.sac, 100, 10, 9000)
            sessions = 1 + (c.total_steps - 1 - c.seed_steps - c.unsup_steps) // c.interact_every
            assert sessions * c.queries_per_session == c.max_feedback, "PEBBLE's sessions spend exactly the budget"
        else:
            round_steps = c.episodes_per_round * length
            assert c.total_steps % round_steps == 0 and c.total_steps // round_steps * c.queries_per_round == c.max_feedback
            assert c.queries_per_round == twin_groups_per_round(c.episodes_per_round, length, c.segment), "every twin group asked once"
            assert c.distinct_queries and c.kl == "exact" and c.replay_window == 200 and c.updates_per_step > 0
    assert online_scale("paper-reconstruction") is EARLIER_SCALES["paper-reconstruction"]
    assert {c.key for c in cells("paper-reconstruction")} == {c.key for c in cells("paper")}, "the same grid, other configs"
    earlier = {c.key: c.config for c in cells("paper-reconstruction")}
    assert all(c.config != earlier[c.key] for c in cells("paper")), "no new cell can be mistaken for a committed earlier one"
    with pytest.raises(ValueError, match="no scale 'paper-2'"):
        online_scale("paper-2")


def test_success_at_equal_distinct_feedback_by_hand():
    from labcore.studies.equal_feedback import success_at_distinct, summarise

    curve = {"env_steps": [0, 10, 20, 30], "queries": [0, 40, 80, 120], "distinct_queries": [0, 40, 80, 100],
             "success": [0.0, 0.2, 0.5, 0.9], "mean_return": [0.0] * 4, "wall_s": [0.0] * 4}
    assert success_at_distinct(curve, 100) == 0.9 and success_at_distinct(curve, 99) == 0.5 and success_at_distinct(curve, 80) == 0.5
    with pytest.raises(ValueError, match="does not count distinct queries"):
        success_at_distinct({**curve, "distinct_queries": []}, 50)
    ppl = [_record("ppl", s, [True]) | {"curve": curve} for s in (0, 1)]
    fewer = dict(curve, distinct_queries=[0, 30, 60, 80], success=[0.0, 0.1, 0.3, 0.4])  # repeats: 80 distinct of 120
    pebble = [_record("pebble", s, [False]) | {"curve": fewer} for s in (0, 1)]
    task = summarise(ppl + pebble)["metaworld/reach-v3"]
    assert task["equal_distinct_queries"] == 80
    assert task["methods"]["ppl"]["success_at_equal_distinct_by_seed"] == [0.5, 0.5]   # PPL's point at 80 distinct, not its last
    assert task["methods"]["pebble"]["success_at_equal_distinct_by_seed"] == [0.4, 0.4]
    assert task["comparisons"]["ppl_minus_pebble_success_at_equal_distinct_over_seeds"][0] == pytest.approx(0.1)
    assert "equal_distinct_queries" not in summarise([_record("ppl", 0, [True]), _record("pebble", 0, [False])])["metaworld/reach-v3"]


def test_claims_read_the_interval_over_seeds_and_budget_problems_name_the_run():
    from labcore.studies.equal_feedback import ONLINE_SCALES, budget_problems, claims, summarise

    def run(method, seed, final):
        r = _record(method, seed, [final > 0.5])
        r["curve"] = dict(r["curve"], success=[0.0, final])
        return r

    task = summarise([run("ppl", 0, 0.9), run("ppl", 1, 0.8), run("pebble", 0, 0.2), run("pebble", 1, 0.3), run("cpl", 0, 0.9)])
    found = {(c["comparison"], c["measure"]): c for c in claims({"tasks": task})}
    final = found[("ppl_minus_pebble", "final_success")]
    assert final["mean"] == pytest.approx(0.6) and final["verdict"] == "ahead" and final["seeds"] == 2   # 0.85 +- 0.07 against 0.25 +- 0.07
    assert found[("ppl_minus_cpl", "final_success")]["verdict"] is None, "one CPL seed: not judged"
    assert ("ppl_minus_pebble", "success_at_equal_distinct") not in found, "no distinct counts in these records: no such claim"
    behind = summarise([run("ppl", 0, 0.1), run("ppl", 1, 0.2), run("pebble", 0, 0.8), run("pebble", 1, 0.9)])
    assert {c["verdict"] for c in claims({"tasks": behind}) if c["measure"] == "final_success"} == {"behind"}
    mixed = summarise([run("ppl", 0, 0.1), run("ppl", 1, 0.9), run("pebble", 0, 0.5), run("pebble", 1, 0.6)])
    assert {c["verdict"] for c in claims({"tasks": mixed}) if c["measure"] == "final_success"} == {"not distinguished"}

    smoke = ONLINE_SCALES["smoke"]
    ok = _record("ppl", 0, [True]) | {"queries": 100}
    ok["curve"] = dict(ok["curve"], env_steps=[0, 1500])
    short = ok | {"seed": 1, "queries": 90}
    assert budget_problems({"tasks": summarise([ok])}, smoke) == []
    assert budget_problems({"tasks": summarise([ok, short])}, smoke) == ["metaworld/reach-v3 ppl seed 1: 90 queries, not 100"]
    late = ok | {"seed": 2, "curve": dict(ok["curve"], env_steps=[0, 1900])}   # rounds of 2 x 150 steps: 1,500 to 1,799 allowed
    assert budget_problems({"tasks": summarise([late])}, smoke) == ["metaworld/reach-v3 ppl seed 2: ended at step 1900, not 1500"]


@pytest.mark.parametrize("method,kl", [("ppl", "exact"), ("ppl", "one_sample"), ("cpl", "exact")])
def test_the_pair_loss_in_one_pass_equals_each_term_from_its_own_call(method, kl):
    from labcore.learn.objectives import biased_preference_loss, kl_one_sample, ppl_pair_loss
    from labcore.online.contrastive import online_kl_steps, online_pair_loss
    from labcore.online.sac import SquashedGaussianActor

    # in float64, so that the two orders of summation agree to far below any difference a wrong term would make
    # (in float32 they differ by a few 1e-7 in the gradient, more or less on another machine or thread count)
    torch.manual_seed(0)
    actor = SquashedGaussianActor(5, 2, (16,), (-5.0, 2.0)).double()
    g = torch.Generator().manual_seed(1)
    seg = {f"{k}_{s}": v for s in "ab" for k, v in {"obs": torch.randn(3, 4, 5, generator=g), "act": torch.rand(3, 4, 2, generator=g) * 1.8 - 0.9,
                                                     "label": torch.randn(3, 4, generator=g), "label_mean": torch.randn(3, 4, 2, generator=g),
                                                     "label_std": torch.rand(3, 4, 2, generator=g) + 0.2}.items()}
    seg = {k: v.double() for k, v in seg.items()}
    seg["y"] = torch.tensor([1.0, 0.0, 0.5], dtype=torch.float64)
    cfg = OnlinePreferenceConfig(kl=kl, lookahead=2)

    def separate():   # each term from its own forward pass, as written in the module docstring
        la, lb = actor.log_prob(seg["obs_a"], seg["act_a"]), actor.log_prob(seg["obs_b"], seg["act_b"])
        if method == "cpl":
            return biased_preference_loss(cfg.alpha * la.sum(-1), cfg.alpha * lb.sum(-1), seg["y"], cfg.contrastive_bias).mean()
        if kl == "exact":
            ka = online_kl_steps(actor, seg["obs_a"], seg["label_mean_a"], seg["label_std_a"])
            kb = online_kl_steps(actor, seg["obs_b"], seg["label_mean_b"], seg["label_std_b"])
        else:
            ka, kb = kl_one_sample(seg["label_a"], la), kl_one_sample(seg["label_b"], lb)
        return ppl_pair_loss(la, lb, ka, kb, seg["y"], cfg.alpha, cfg.gamma, cfg.lookahead, cfg.contrastive_bias).mean()

    grads = []
    for loss_fn in (lambda: online_pair_loss(method, actor, seg, cfg), separate):
        actor.zero_grad()
        loss = loss_fn()
        loss.backward()
        grads.append((loss.item(), torch.cat([p.grad.flatten() for p in actor.parameters()])))
    assert grads[0][0] == pytest.approx(grads[1][0], rel=1e-12)
    torch.testing.assert_close(grads[0][1], grads[1][1], rtol=1e-10, atol=1e-13)


def test_every_committed_cell_of_the_bpref_protocol_is_current_and_got_its_budget():
    import json

    from labcore.core.paths import RESULTS_DIR
    from labcore.studies.equal_feedback import ONLINE_SCALES, budget_problems

    committed = _committed_cells_current("paper", "online_study_bpref")
    merged = json.loads((RESULTS_DIR / "online_paper_bpref.json").read_text())
    assert merged["cells_done"] == committed and budget_problems(merged, ONLINE_SCALES["paper"]) == []
