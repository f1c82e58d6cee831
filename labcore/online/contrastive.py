"""Online PPL and online CPL: no critic, no reward model, only the policy and its own labelled segments (notebook 07).

The loop, one round at a time:

1. roll out the current policy ``pi_theta`` (sampling) for ``episodes_per_round``
   episodes, storing every executed action's exact log-density under the
   policy that acted, ``log mu_sigma(a_t|s_t)``: an online learner knows its own
   policy label for free;
2. cut the episodes into ``segment``-step segments and ask the teacher about
   ``queries_per_round`` pairs of them (until ``max_feedback``; which pairs: below);
3. make ``updates_per_round`` gradient steps on minibatches of every answered
   pair so far, with

   * PPL: ``S(sigma) = sum_t gamma^t alpha [log pi_theta(a_t|s_t) - sum_{k=1..L} gamma^k KL_{t+k}]``
     with ``KL_t = KL(mu_sigma(.|s_t) || pi_theta(.|s_t))``, loss :func:`labcore.learn.objectives.ppl_pair_loss`. The
     acting policy is a squashed Gaussian, so its label is stored as the pre-tanh mean and std at each state and
     ``KL_t`` taken in closed form (``kl='exact'``): ``tanh`` is a bijection, so the KL of two squashed Gaussians is
     that of their pre-tanh Gaussians (:func:`labcore.learn.objectives.gaussian_kl`), and its gradient depends on the
     label. ``kl='one_sample'`` is the earlier estimate ``log mu_sigma(a_t|s_t) - log pi_theta(a_t|s_t)`` at the
     recorded action (:func:`labcore.learn.objectives.kl_one_sample`), whose pi-dependent part is the label-free
     ``-log pi_theta(a_t|s_t)``: the label only adds a constant;
   * CPL: ``S(sigma) = alpha sum_t log pi_theta(a_t|s_t)``;

   both through :func:`labcore.learn.objectives.biased_preference_loss`, ``y softplus(-(S_a - lambda S_b)) + (1 - y)
   softplus(-(S_b - lambda S_a))``, with CPL's conservative bias ``lambda``.

Choices where the PPL paper is silent, each one field of
:class:`OnlinePreferenceConfig` so a notebook can flip it. Queries compare
*twins* (``pairing='twins'``): episodes run in pairs from the same goal and
initial state, and a query asks about the same slot of two twins. CPL and PPL
are derived for preferences that follow regret (the summed advantage of the
actions); the teacher compares returns, and the return of a randomly placed
segment mostly says when and where it was cut (notebook 04), which twins rule
out for the first slot and reduce for the later ones. ``pairing='uniform'``
draws any two segments of the latest round (``query_from='latest'``: they carry
the labels of the policy now acting) or of all rounds (``'all'``);
``distinct_queries`` asks no pair twice, so that the feedback budget counts
different questions. By default every answered pair stays in the training set
(old pairs keep their old labels, which is exactly what the KL term is for) and
minibatches are drawn from all of them; ``replay_window`` keeps only the most
recent answered pairs (B-Pref queries only its last 100 episodes), so that the
pairs of the policy now acting are not swamped by the first rounds';
both scores share CPL's conservative bias and PPL looks ``lookahead = 1`` step
ahead, as in notebook 04's study, so that only the score differs; the policy is
the squashed Gaussian of :mod:`labcore.online.sac` (state-dependent std, log-std
bounded), so the label is an exact density of the executed action.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

import numpy as np
import torch

from labcore.data.labels import Teacher
from labcore.learn.objectives import CPL_ALPHA, biased_preference_loss, gaussian_kl, kl_one_sample, ppl_pair_loss
from labcore.online.common import (GoalEnvironments, LearningCurve, OnlineRun, SegmentStore, distinct_pairs, episode_seed, evaluate_actor,
                            training_env_kwargs, twin_groups_per_round, twin_pairs, uniform_pairs)
from labcore.online.sac import SquashedGaussianActor

ONLINE_METHODS = ("ppl", "cpl")
ONLINE_KL = ("exact", "one_sample")
"""How online PPL's per-step KL is computed: in closed form from the stored label (the acting policy's pre-tanh
Gaussian), or the one-sample estimate at the recorded action."""


@dataclass(frozen=True)
class OnlinePreferenceConfig:
    """One online PPL or CPL run."""

    total_steps: int = 100_000
    """Environment steps in all."""
    max_episode_steps: int = 150
    """Episode length."""
    episodes_per_round: int = 10
    """Episodes collected with the current policy before each update."""
    segment: int = 50
    """Steps per segment (PEBBLE's queries use 50)."""
    max_feedback: int = 1400
    """Teacher queries in all."""
    queries_per_round: int = 100
    """Queries asked after each round's collection, while the budget lasts."""
    pairing: str = "twins"
    """``twins``: episodes run in pairs from the same goal and initial state, and a query compares the same slot of
    two twins (so the teacher's return comparison is about the actions, not about when or where a segment was cut);
    ``uniform``: any two segments (of the round, or of all rounds, see ``query_from``)."""
    query_from: str = "latest"
    """``uniform`` pairing only: ``latest`` draws among this round's segments, ``all`` among every segment so far."""
    updates_per_round: int = 100
    """Gradient steps after each round."""
    batch_size: int = 64
    """Pairs per gradient step."""
    lr: float = 3e-4
    """Adam learning rate."""
    alpha: float = CPL_ALPHA
    """Temperature of the score (CPL's default)."""
    gamma: float = 0.99
    """Discount inside PPL's score and look-ahead."""
    contrastive_bias: float = 0.5
    """The conservative bias of both scores (CPL's default; notebook 04's PPL uses it too, so only the score differs)."""
    lookahead: int = 1
    """``L``, the KL look-ahead of PPL's score in steps (notebook 04's study uses 1; the segment length uses all of it)."""
    hidden: tuple[int, ...] = (256, 256)
    """Actor widths."""
    log_std_bounds: tuple[float, float] = (-5.0, 2.0)
    """The actor's log-std range."""
    eval_every: int = 5000
    """Steps between evaluations (at the end of the round that crosses it)."""
    eval_episodes: int = 10
    """Deterministic episodes per evaluation."""
    kl: str = "one_sample"
    """PPL's per-step KL (``ONLINE_KL``): ``exact``, the closed form from the stored label, whose gradient depends on
    the label; ``one_sample``, the earlier estimate at the recorded action, which adds only a constant to the
    label-free score."""
    replay_window: int = 0
    """Answered pairs minibatches are drawn from: the most recent ``replay_window`` (0: every pair answered so far)."""
    distinct_queries: bool = False
    """Ask no pair twice (twins drawn without replacement: ``queries_per_round`` must not exceed the round's twin
    groups, ``twin_groups_per_round``); otherwise queries are drawn with replacement and some repeat."""
    updates_per_step: float = 0.0
    """Gradient steps per environment step of the round (``round(updates_per_step * steps)``); 0: ``updates_per_round``."""

    def __post_init__(self) -> None:
        if self.pairing not in ("twins", "uniform"):
            raise ValueError(f"pairing must be 'twins' or 'uniform'; got {self.pairing!r}.")
        if self.pairing == "twins" and self.episodes_per_round % 2:
            raise ValueError(f"twin pairing runs episodes in pairs: episodes_per_round must be even; got {self.episodes_per_round}.")
        if self.query_from not in ("latest", "all"):
            raise ValueError(f"query_from must be 'latest' or 'all'; got {self.query_from!r}.")
        if self.segment > self.max_episode_steps:
            raise ValueError(f"segments ({self.segment} steps) cannot be longer than episodes ({self.max_episode_steps}).")
        if min(self.episodes_per_round, self.updates_per_round, self.batch_size, self.queries_per_round) < 1:
            raise ValueError("episodes_per_round, updates_per_round, batch_size and queries_per_round must be at least 1.")
        if self.kl not in ONLINE_KL:
            raise ValueError(f"kl must be one of {ONLINE_KL}; got {self.kl!r}.")
        if self.replay_window < 0 or self.updates_per_step < 0 or self.lookahead < 0:
            raise ValueError("replay_window, updates_per_step and lookahead must be >= 0.")
        groups = twin_groups_per_round(self.episodes_per_round, self.max_episode_steps, self.segment)
        if self.distinct_queries and self.pairing == "twins" and self.queries_per_round > groups:
            raise ValueError(f"{self.queries_per_round} distinct twin queries per round, but a round of {self.episodes_per_round} episodes has "
                             f"{groups} twin groups; collect more episodes per round or ask fewer queries.")

    def updates_for(self, steps: int) -> int:
        """Gradient steps after a round of ``steps`` environment steps."""
        return int(round(self.updates_per_step * steps)) if self.updates_per_step > 0 else self.updates_per_round


def online_kl_steps(actor: SquashedGaussianActor, obs: torch.Tensor, label_mean: torch.Tensor, label_std: torch.Tensor) -> torch.Tensor:
    """``KL(mu_sigma(.|s_t) || pi_theta(.|s_t))`` per step, in closed form: both are squashed Gaussians, and ``tanh``
    (a bijection) leaves the KL of their pre-tanh Gaussians unchanged; ``obs [B, H, d]``, ``label_* [B, H, A]`` -> ``[B, H]``."""
    return kl_given_distribution(*actor.distribution(obs), label_mean, label_std)


def kl_given_distribution(mu: torch.Tensor, std: torch.Tensor, label_mean: torch.Tensor, label_std: torch.Tensor) -> torch.Tensor:
    """:func:`online_kl_steps` from the policy's pre-tanh ``(mu, std) [B, H, A]`` at the segments' states."""
    if torch.isnan(label_mean).any() or torch.isnan(label_std).any():
        raise ValueError("the exact KL needs each segment's label as a distribution (label_mean, label_std); these segments carry only "
                         "log-densities: use kl='one_sample'.")
    return gaussian_kl(label_mean, label_std, mu, std)


def online_pair_loss(method: str, actor: SquashedGaussianActor, segments: dict[str, torch.Tensor], config: OnlinePreferenceConfig) -> torch.Tensor:
    """The minibatch loss of ``method`` on labelled pairs: ``segments`` holds ``obs_a [B, H, d]``, ``act_a [B, H, A]``,
    ``label_a [B, H]`` (the behaviour log-densities), ``label_mean_a``, ``label_std_a [B, H, A]`` (the behaviour
    policy's pre-tanh Gaussian), the same for ``b``, and ``y [B]`` = ``P(a preferred)``. Returns ``[]``."""
    both = lambda name: torch.cat([segments[f"{name}_a"], segments[f"{name}_b"]])  # noqa: E731
    # one forward pass over both sides serves the log-densities and the exact KL alike (a quarter of the passes of
    # computing each from its own call; the same values and gradient)
    mu, std = actor.distribution(both("obs"))
    logp_a, logp_b = actor.log_prob_given_distribution(mu, std, both("act")).chunk(2)
    if method == "ppl":
        if config.kl == "exact":
            kl_a, kl_b = kl_given_distribution(mu, std, both("label_mean"), both("label_std")).chunk(2)
        else:
            kl_a, kl_b = kl_one_sample(segments["label_a"], logp_a), kl_one_sample(segments["label_b"], logp_b)
        loss = ppl_pair_loss(logp_a, logp_b, kl_a, kl_b, segments["y"], config.alpha, config.gamma, config.lookahead, config.contrastive_bias)
    elif method == "cpl":
        loss = biased_preference_loss(config.alpha * logp_a.sum(-1), config.alpha * logp_b.sum(-1), segments["y"], config.contrastive_bias)
    else:
        raise ValueError(f"online method must be one of {ONLINE_METHODS}; got {method!r}.")
    return loss.mean()


def pair_batch(store: SegmentStore, a: np.ndarray, b: np.ndarray, y: np.ndarray) -> dict[str, torch.Tensor]:
    """The tensors :func:`online_pair_loss` reads, for segments ``a [B]`` and ``b [B]`` of ``store`` and targets ``y [B]``."""
    def side(index, name):
        return {f"obs_{name}": torch.from_numpy(np.stack([store.obs[i] for i in index])),
                f"act_{name}": torch.from_numpy(np.stack([store.actions[i] for i in index])),
                f"label_{name}": torch.from_numpy(np.stack([store.behaviour_log_prob[i] for i in index]).astype(np.float32)),
                f"label_mean_{name}": torch.from_numpy(np.stack([store.label_mean[i] for i in index]).astype(np.float32)),
                f"label_std_{name}": torch.from_numpy(np.stack([store.label_std[i] for i in index]).astype(np.float32))}
    return side(a, "a") | side(b, "b") | {"y": torch.as_tensor(np.asarray(y), dtype=torch.float32)}


def train_on_pairs(method: str, actor: SquashedGaussianActor, optimizer: torch.optim.Optimizer, store: SegmentStore, pairs: np.ndarray,
                   y: np.ndarray, updates: int, config: OnlinePreferenceConfig, rng: np.random.Generator) -> list[float]:
    """``updates`` Adam steps of :func:`online_pair_loss` on minibatches (``config.batch_size``, drawn with replacement)
    of the answered ``pairs [P, 2]`` (indices into ``store``, oldest first) with targets ``y [P]``, from the last
    ``config.replay_window`` of them (all when 0). Returns the losses."""
    if len(pairs) != len(y) or len(pairs) == 0:
        raise ValueError(f"need one target per pair and at least one pair; got {len(pairs)} pairs and {len(y)} targets.")
    first = replay_start(len(pairs), config.replay_window)
    losses = []
    for _ in range(updates):
        pick = first + rng.integers(0, len(pairs) - first, size=min(config.batch_size, len(pairs) - first))
        loss = online_pair_loss(method, actor, pair_batch(store, pairs[pick, 0], pairs[pick, 1], y[pick]), config)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    return losses


def replay_start(pairs: int, window: int) -> int:
    """Index of the oldest answered pair a minibatch may draw (``window`` 0: the first of all)."""
    return max(0, pairs - window) if window > 0 else 0


def collect_episode(envs: GoalEnvironments, actor: SquashedGaussianActor, situation: int, seed: int, rng: np.random.Generator,
                    with_label: bool = False):
    """One sampled training episode from situation ``situation`` (its goal and reset seed; twins share one):
    ``(obs [T, d], actions [T, A], rewards [T], log_prob [T], success)``, and with ``with_label`` the acting policy's
    pre-tanh ``(mean [T, A], std [T, A])`` as well (the same draws: the label costs no randomness)."""
    kwargs = training_env_kwargs(envs.env_id, situation)
    obs = envs.reset(kwargs["goal"], kwargs.get("benchmark_seed", 0), seed=episode_seed(seed, "train", situation))
    states, actions, rewards, log_probs, means, stds, success = [], [], [], [], [], [], False
    for _ in range(envs.max_episode_steps):
        step = actor.sample_bounded(obs, rng)
        action, log_prob = step.executed, step.log_prob
        states.append(obs)
        means.append(step.mean)
        stds.append(step.std)
        next_obs, reward, terminated, truncated, info = envs.step(action)
        actions.append(action)
        rewards.append(float(reward))
        log_probs.append(log_prob)
        success = success or bool(info.get("success", False))
        obs = np.asarray(next_obs, dtype=np.float64)
        if terminated or truncated:
            break
    episode = (np.asarray(states), np.asarray(actions), np.asarray(rewards), np.asarray(log_probs), success)
    return episode + ((np.asarray(means), np.asarray(stds)) if with_label else ())


def run_online_preferences(method: str, env_id: str, config: OnlinePreferenceConfig, teacher: Teacher, seed: int, progress=None,
                           on_evaluation=None) -> OnlineRun:
    """One online ``method`` (``'ppl'`` or ``'cpl'``) run with ``seed``; same return type as :func:`labcore.online.pebble.run_pebble`."""
    if method not in ONLINE_METHODS:
        raise ValueError(f"online method must be one of {ONLINE_METHODS}; got {method!r}.")
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    envs, eval_envs = GoalEnvironments(env_id, config.max_episode_steps), GoalEnvironments(env_id, config.max_episode_steps)
    torch.manual_seed(seed)
    actor = SquashedGaussianActor(envs.observation_size, envs.action_size, config.hidden, config.log_std_bounds)
    optimizer = torch.optim.Adam(actor.parameters(), lr=config.lr)
    store, curve = SegmentStore(config.segment), LearningCurve()
    pairs, labels = [], []
    evaluation = evaluate_actor(eval_envs, actor, config.eval_episodes, seed)
    curve.add(0, 0, evaluation, time.perf_counter() - started, distinct_queries=0)
    steps, episode, feedback, updates, round_index, next_eval = 0, 0, 0, 0, 0, config.eval_every
    asked: set = set()  # unordered pairs asked so far (distinct_queries)
    while steps < config.total_steps:
        round_steps = 0
        for _ in range(config.episodes_per_round):
            situation = episode // 2 if config.pairing == "twins" else episode
            obs, actions, rewards, log_prob, _, mean, std = collect_episode(envs, actor, situation, seed, rng, with_label=True)
            store.add_episode(obs, actions, rewards, log_prob, round_index, episode, label_mean=mean, label_std=std)
            round_steps += len(actions)
            steps += len(actions)
            episode += 1
            if progress is not None:
                progress.update(len(actions))
        if feedback < config.max_feedback:
            n = min(config.queries_per_round, config.max_feedback - feedback)
            if config.pairing == "twins":
                query = twin_pairs(store, round_index, n, rng, distinct=config.distinct_queries)
            elif config.distinct_queries:
                query = distinct_pairs(store.indices(config.query_from, round_index), n, rng, asked)
            else:
                query = uniform_pairs(store.indices(config.query_from, round_index), n, rng)
            asked.update((int(min(q)), int(max(q))) for q in query)
            rewards = np.stack([[store.true_rewards[i] for i in q] for q in query])
            y, answered = teacher.label(rewards, rng)
            pairs.extend(query[answered].tolist())
            labels.extend(y[answered].tolist())
            feedback += n
        if pairs:
            n_updates = config.updates_for(round_steps)
            train_on_pairs(method, actor, optimizer, store, np.asarray(pairs), np.asarray(labels), n_updates, config, rng)
            updates += n_updates
        round_index += 1
        if steps >= next_eval or steps >= config.total_steps:
            evaluation = evaluate_actor(eval_envs, actor, config.eval_episodes, seed)
            curve.add(steps, feedback, evaluation, time.perf_counter() - started, distinct_queries=len(asked))
            while next_eval <= steps:
                next_eval += config.eval_every
            if on_evaluation is not None:
                on_evaluation(curve)
    return OnlineRun(method, env_id, seed, asdict(config), curve, feedback, round(time.perf_counter() - started, 1), updates,
                     {"answered": len(labels), "segments": len(store), "distinct_queries": len(asked)}, evaluation.successes, actor)
