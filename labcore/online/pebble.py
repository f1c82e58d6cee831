"""PEBBLE (Lee, Smith and Abbeel 2021): SAC on a reward learned from a teacher's preferences (notebook 07).

Read from the authors' code (``rll-research/BPref``: ``train_PEBBLE.py``,
``reward_model.py``, ``agent/sac.py``), in the notebook's symbols:

1. ``seed_steps`` of uniformly random actions.
2. ``unsup_steps`` of *unsupervised pre-training*: SAC maximises an intrinsic
   reward, the particle estimate of state entropy
   ``r_int(s) = ||s - s^(k)||``, the distance from ``s`` to its ``k``-th
   nearest neighbour among all stored states (:func:`knn_state_entropy`),
   divided by a running standard deviation of those distances.
3. Then every ``interact_every`` steps, while the feedback budget lasts: pick
   ``queries_per_session`` pairs of ``segment``-step segments (uniformly, or the
   most disputed of ``large_batch`` times as many, :func:`disagreement`), ask
   the teacher, and fit an ensemble of reward networks by Bradley-Terry,
   ``P(sigma_a > sigma_b) = sigmoid(sum_t r(a) - sum_t r(b))``
   (:meth:`RewardEnsemble.preference_logits`), until the ensemble's training
   accuracy exceeds 97% or ``reward_epochs`` passes. After every reward update
   every stored transition is relabelled with the ensemble's mean reward.
   At the first feedback session the critics are reset (exploration taught them
   the intrinsic reward) and ``reset_updates`` SAC updates are made at once.
4. One SAC update per environment step on the learned reward.

Differences from the authors' code, each deliberate: the running standard
deviation uses the correct parallel-moments update (B-Pref's
``update_mean_var_count_from_moments`` adds ``batch_count / tot_count`` to the
mean instead of multiplying ``delta`` by it; only its ``std`` is used, which
that slip leaves nearly unchanged); the teacher is the lab's
:class:`labcore.data.labels.Teacher` (B-Pref's models, ``label = P(first
preferred)``); networks and batch sizes are :class:`PebbleConfig` fields.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from labcore.data.labels import Teacher
from labcore.online.common import GoalEnvironments, LearningCurve, OnlineRun, episode_seed, evaluate_actor, training_env_kwargs
from labcore.online.sac import ReplayBuffer, SACAgent, SACConfig


def knn_state_entropy(obs: torch.Tensor, all_obs: torch.Tensor, k: int, chunk: int = 4096) -> torch.Tensor:
    """Particle state-entropy reward: distance from each ``obs [B, d]`` to its ``k``-th nearest neighbour in ``all_obs [N, d]``.

    The batch is drawn from ``all_obs``, so each state's nearest "neighbour" is itself at distance 0: the ``k``-th
    neighbour is the ``(k + 1)``-th smallest distance, as in B-Pref. Returns ``[B]``.
    """
    if obs.ndim != 2 or all_obs.ndim != 2 or obs.shape[1] != all_obs.shape[1]:
        raise ValueError(f"obs [B, d] and all_obs [N, d] must share d; got {tuple(obs.shape)} and {tuple(all_obs.shape)}.")
    if not (1 <= k < len(all_obs)):
        raise ValueError(f"k must lie in 1..{len(all_obs) - 1} (the stored states less one); got {k}.")
    distances = torch.cat([torch.cdist(obs, all_obs[i:i + chunk]) for i in range(0, len(all_obs), chunk)], dim=1)
    return torch.kthvalue(distances, k + 1, dim=1).values


class RunningStd:
    """Running mean and variance over batches (Chan et al.'s parallel update)."""

    def __init__(self) -> None:
        self.mean, self.var, self.count = 0.0, 1.0, 1e-4

    def update(self, x: torch.Tensor) -> None:
        batch_mean, batch_var, n = float(x.mean()), float(x.var(unbiased=False)), x.numel()
        delta, total = batch_mean - self.mean, self.count + n
        self.mean += delta * n / total
        self.var = (self.var * self.count + batch_var * n + delta ** 2 * self.count * n / total) / total
        self.count = total

    @property
    def std(self) -> float:
        return float(np.sqrt(self.var))


class RewardEnsemble(nn.Module):
    """``M`` reward networks ``r_m(s, a)`` (three LeakyReLU layers and a ``tanh`` output, as B-Pref's ``gen_net``)."""

    def __init__(self, obs_dim: int, act_dim: int, members: int = 3, hidden: int = 256, layers: int = 3):
        super().__init__()
        def member() -> nn.Sequential:
            blocks: list[nn.Module] = []
            width = obs_dim + act_dim
            for _ in range(layers):
                blocks += [nn.Linear(width, hidden), nn.LeakyReLU()]
                width = hidden
            return nn.Sequential(*blocks, nn.Linear(width, 1), nn.Tanh())
        self.members = nn.ModuleList(member() for _ in range(members))

    def rewards(self, obs: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """Every member's per-step reward: ``[..., obs_dim]``, ``[..., A]`` -> ``[M, ...]``."""
        x = torch.cat([obs, actions], dim=-1)
        return torch.stack([m(x).squeeze(-1) for m in self.members])

    def preference_logits(self, obs_a, act_a, obs_b, act_b) -> torch.Tensor:
        """``sum_t r_m(a) - sum_t r_m(b)`` per member: segments ``[B, H, .]`` -> ``[M, B]`` (sigmoid = ``P(a preferred)``)."""
        return self.rewards(obs_a, act_a).sum(-1) - self.rewards(obs_b, act_b).sum(-1)

    @torch.no_grad()
    def mean_reward(self, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
        """The relabelling reward, the members' mean: ``[N, obs_dim]``, ``[N, A]`` -> ``[N]``."""
        return self.rewards(torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(actions, dtype=torch.float32)).mean(0).numpy()


def bradley_terry_soft_loss(logits: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Cross-entropy with soft targets: ``-(y log sigmoid(z) + (1 - y) log sigmoid(-z))``; ``logits [..., B]``, ``y [B]`` -> ``[..., B]``."""
    return -(y * F.logsigmoid(logits) + (1 - y) * F.logsigmoid(-logits))


@torch.no_grad()
def disagreement(ensemble: RewardEnsemble, obs_a, act_a, obs_b, act_b) -> np.ndarray:
    """Standard deviation over members of ``P_m(a preferred)``: ``[B]`` (B-Pref's ``disagreement_sampling`` score)."""
    p = torch.sigmoid(ensemble.preference_logits(*(torch.as_tensor(x, dtype=torch.float32) for x in (obs_a, act_a, obs_b, act_b))))
    return p.std(dim=0, unbiased=False).numpy()


@dataclass
class PreferenceData:
    """Every answered query: segment arrays ``[Q, H, .]`` and the teacher's ``y = P(a preferred)``."""

    obs_a: list = field(default_factory=list)
    act_a: list = field(default_factory=list)
    obs_b: list = field(default_factory=list)
    act_b: list = field(default_factory=list)
    y: list = field(default_factory=list)

    def extend(self, obs_a, act_a, obs_b, act_b, y) -> None:
        for store, new in zip((self.obs_a, self.act_a, self.obs_b, self.act_b, self.y), (obs_a, act_a, obs_b, act_b, y)):
            store.extend(list(new))

    def __len__(self) -> int:
        return len(self.y)

    def tensors(self) -> tuple[torch.Tensor, ...]:
        return tuple(torch.as_tensor(np.asarray(x), dtype=torch.float32) for x in (self.obs_a, self.act_a, self.obs_b, self.act_b, self.y))


def fit_reward_ensemble(ensemble: RewardEnsemble, optimizer: torch.optim.Optimizer, data: PreferenceData, epochs: int, batch_size: int,
                        rng: np.random.Generator, stop_accuracy: float = 0.97) -> float:
    """B-Pref's ``train_reward``: each pass gives every member its own shuffled minibatches of all answered queries;
    stop once the members' mean accuracy (on decided queries) exceeds ``stop_accuracy``. Returns the last accuracy."""
    obs_a, act_a, obs_b, act_b, y = data.tensors()
    n, accuracy = len(y), 0.0
    for _ in range(epochs):
        orders = [rng.permutation(n) for _ in ensemble.members]
        correct, decided = 0, 0
        for start in range(0, n, batch_size):
            loss = 0.0
            for m, member_order in enumerate(orders):
                idx = torch.from_numpy(member_order[start:start + batch_size])
                x = torch.cat([obs_a[idx], act_a[idx]], -1), torch.cat([obs_b[idx], act_b[idx]], -1)
                logits = ensemble.members[m](x[0]).squeeze(-1).sum(-1) - ensemble.members[m](x[1]).squeeze(-1).sum(-1)
                loss = loss + bradley_terry_soft_loss(logits, y[idx]).mean()
                strict = y[idx] != 0.5
                correct += int(((logits > 0) == (y[idx] > 0.5))[strict].sum())
                decided += int(strict.sum())
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
        accuracy = correct / max(decided, 1)
        if accuracy > stop_accuracy:
            break
    return accuracy


@dataclass(frozen=True)
class PebbleConfig:
    """One PEBBLE run (defaults: B-Pref's ``train_PEBBLE.yaml`` except where the field says)."""

    total_steps: int = 100_000
    """Environment steps (one SAC update each after the random phase)."""
    max_episode_steps: int = 150
    """Episode length (the lab's Meta-World episodes; dm_control's own is 1000)."""
    seed_steps: int = 1000
    """Uniformly random actions first."""
    unsup_steps: int = 5000
    """Then this many steps of state-entropy pre-training (0: PEBBLE without pre-training)."""
    interact_every: int = 5000
    """Steps between feedback sessions."""
    max_feedback: int = 1400
    """Teacher queries in all."""
    queries_per_session: int = 128
    """Queries per feedback session (B-Pref's ``reward_batch``)."""
    selection: str = "disagreement"
    """``uniform`` or ``disagreement`` (the first session is always uniform, as in B-Pref)."""
    large_batch: int = 10
    """Disagreement picks the most disputed ``queries_per_session`` of this many times as many candidates."""
    segment: int = 50
    """Steps per queried segment."""
    query_pool_episodes: int = 0
    """Queries are drawn from the last this many finished episodes, a FIFO (B-Pref's ``max_size``: 100); 0: from every
    finished episode since step 0."""
    ensemble_size: int = 3
    """Reward networks."""
    reward_hidden: int = 256
    """Width of each reward network's three hidden layers."""
    reward_lr: float = 3e-4
    """Adam learning rate of the reward ensemble."""
    reward_epochs: int = 200
    """At most this many passes over the answered queries per session (stop above 97% accuracy)."""
    reward_batch_size: int = 128
    """Queries per reward minibatch."""
    reset_updates: int = 100
    """SAC updates made at once after the critics are reset at the first session."""
    knn_k: int = 5
    """``k`` of the state-entropy estimate."""
    eval_every: int = 5000
    """Steps between evaluations."""
    eval_episodes: int = 10
    """Deterministic episodes per evaluation."""
    sac: SACConfig = SACConfig()
    """The SAC learner."""

    def __post_init__(self) -> None:
        if self.selection not in ("uniform", "disagreement"):
            raise ValueError(f"selection must be 'uniform' or 'disagreement'; got {self.selection!r}.")
        if self.total_steps < self.seed_steps + self.unsup_steps + 1:
            raise ValueError("total_steps must exceed seed_steps + unsup_steps.")
        if self.segment > self.max_episode_steps:
            raise ValueError(f"segments ({self.segment} steps) cannot be longer than episodes ({self.max_episode_steps}).")
        if self.query_pool_episodes < 0:
            raise ValueError(f"query_pool_episodes must be >= 0 (0: every episode); got {self.query_pool_episodes}.")


BPREF_METAWORLD_SAC = SACConfig(hidden=(256, 256, 256), batch_size=512, actor_lr=3e-4, critic_lr=3e-4, alpha_lr=1e-4,
                                orthogonal_init=True)
"""SAC as B-Pref's Meta-World scripts run it (``scripts/<task>/<budget>/<teacher>/run_PEBBLE.sh``: ``hidden_depth=3``,
``hidden_dim=256``, ``batch_size=512``, actor and critic lr ``3e-4``; the temperature's lr stays at ``agent/sac.yaml``'s
``1e-4``; ``utils.weight_init`` is orthogonal)."""

BPREF_METAWORLD = PebbleConfig(max_episode_steps=500, seed_steps=1000, unsup_steps=9000, interact_every=5000, queries_per_session=50,
                               reward_epochs=10, query_pool_episodes=100, sac=BPREF_METAWORLD_SAC)
"""PEBBLE with every setting of B-Pref's Meta-World scripts that the lab's defaults (``train_PEBBLE.yaml``) do not
already have: episodes of Meta-World's own ``max_path_length`` (500), ``num_unsup_steps=9000``, ``num_interact=5000``,
``reward_batch=50``, ``reward_update=10``, queries from the reward model's last 100 episodes (``max_size=100``), and
:data:`BPREF_METAWORLD_SAC`. The step and feedback budgets (``total_steps``, ``max_feedback``) are the study's."""


def query_pool(episode_bounds: list[tuple[int, int]], episodes: int) -> list[tuple[int, int]]:
    """The finished episodes queries are drawn from: the last ``episodes`` of them (a FIFO), or all when 0."""
    return list(episode_bounds[-episodes:]) if episodes > 0 else list(episode_bounds)


def _query_pairs(episode_bounds: list[tuple[int, int]], segment: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs of segment start indices into the replay buffer, each inside one finished episode (B-Pref's ``get_queries``)."""
    bounds = np.array([b for b in episode_bounds if b[1] - b[0] >= segment])
    if len(bounds) < 1:
        raise ValueError(f"no finished episode has {segment} steps yet.")
    episodes = rng.integers(0, len(bounds), size=(n, 2))
    offsets = rng.integers(0, bounds[episodes, 1] - bounds[episodes, 0] - segment + 1)
    return bounds[episodes, 0] + offsets


def run_pebble(env_id: str, config: PebbleConfig, teacher: Teacher, seed: int, progress=None, on_evaluation=None) -> OnlineRun:
    """One PEBBLE run on ``env_id`` with ``seed`` (every random draw: numpy generator, torch generator, initial weights).

    ``progress``: a tqdm-like bar updated per step; ``on_evaluation(curve)`` is called after each evaluation (the
    notebook streams the curve to Rerun from it).
    """
    started = time.perf_counter()
    rng = np.random.default_rng(seed)
    envs = GoalEnvironments(env_id, config.max_episode_steps)
    obs_dim, act_dim = envs.observation_size, envs.action_size
    agent = SACAgent(obs_dim, act_dim, config.sac, seed)
    ensemble = RewardEnsemble(obs_dim, act_dim, config.ensemble_size, config.reward_hidden)
    reward_optimizer = torch.optim.Adam(ensemble.parameters(), lr=config.reward_lr)
    buffer = ReplayBuffer(obs_dim, act_dim, config.total_steps)
    data, curve, entropy_scale = PreferenceData(), LearningCurve(), RunningStd()
    episode_bounds: list[tuple[int, int]] = []
    eval_envs = GoalEnvironments(env_id, config.max_episode_steps)
    feedback, first_session, since_session, episode, updates, accuracy = 0, True, 0, 0, 0, float("nan")
    asked: set = set()  # the (start, start) pairs asked, unordered: the distinct queries
    learning_start = config.seed_steps + config.unsup_steps

    def feedback_session() -> None:
        nonlocal feedback, accuracy
        n = min(config.queries_per_session, config.max_feedback - feedback)
        many = n * (config.large_batch if (config.selection == "disagreement" and not first_session) else 1)
        starts = _query_pairs(query_pool(episode_bounds, config.query_pool_episodes), config.segment, many, rng)
        window = starts[..., None] + np.arange(config.segment)  # [many, 2, H] buffer indices
        if many > n:
            score = disagreement(ensemble, buffer.obs[window[:, 0]], buffer.actions[window[:, 0]], buffer.obs[window[:, 1]], buffer.actions[window[:, 1]])
            window = window[np.argsort(-score, kind="stable")[:n]]
        asked.update((int(min(a, b)), int(max(a, b))) for a, b in window[:, :, 0])
        y, answered = teacher.label(buffer.true_reward[window].astype(np.float64), rng)
        window, y = window[answered], y[answered]
        data.extend(buffer.obs[window[:, 0]], buffer.actions[window[:, 0]], buffer.obs[window[:, 1]], buffer.actions[window[:, 1]], y)
        feedback += n
        if len(data):
            accuracy = fit_reward_ensemble(ensemble, reward_optimizer, data, config.reward_epochs, config.reward_batch_size, rng)
            buffer.relabel(ensemble.mean_reward)

    start = evaluate_actor(eval_envs, agent.actor, config.eval_episodes, seed)
    curve.add(0, 0, start, time.perf_counter() - started, distinct_queries=0)
    final = start.successes
    obs = envs.reset(**training_env_kwargs(env_id, 0), seed=episode_seed(seed, "train", 0))
    episode_start, episode_step = 0, 0
    for step in range(config.total_steps):
        if step < config.seed_steps:
            action = rng.uniform(-1.0, 1.0, act_dim)
        else:
            action, _ = agent.actor.act(obs, rng)
        if step == learning_start:
            feedback_session()
            first_session = False
            agent.reset_critic()
            for _ in range(config.reset_updates):
                agent.update(buffer.sample(config.sac.batch_size, rng))
            updates += config.reset_updates
            since_session = 0
        elif step > learning_start:
            if feedback < config.max_feedback and since_session == config.interact_every:
                feedback_session()
                since_session = 0
            agent.update(buffer.sample(config.sac.batch_size, rng))
            updates += 1
        elif step > config.seed_steps:
            batch = buffer.sample(config.sac.batch_size, rng)
            all_obs = torch.from_numpy(buffer.obs[:buffer.size])
            with torch.no_grad():
                intrinsic = knn_state_entropy(batch["obs"], all_obs, min(config.knn_k, buffer.size - 1))
            entropy_scale.update(intrinsic)
            agent.update(batch, reward=intrinsic / entropy_scale.std)
            updates += 1

        next_obs, true_reward, terminated, truncated, info = envs.step(action)
        learned = float(ensemble.mean_reward(obs[None], np.asarray(action)[None])[0]) if step >= learning_start else 0.0
        buffer.add(obs, action, learned, float(true_reward), next_obs, terminated)  # a time limit is not an end: keep bootstrapping
        obs, episode_step, since_session = np.asarray(next_obs, dtype=np.float64), episode_step + 1, since_session + 1
        if terminated or truncated:
            episode_bounds.append((episode_start, buffer.size))
            episode += 1
            episode_start, episode_step = buffer.size, 0
            obs = envs.reset(**training_env_kwargs(env_id, episode), seed=episode_seed(seed, "train", episode))
        if (step + 1) % config.eval_every == 0:
            evaluation = evaluate_actor(eval_envs, agent.actor, config.eval_episodes, seed)
            final = evaluation.successes
            curve.add(step + 1, feedback, evaluation, time.perf_counter() - started, distinct_queries=len(asked))
            if on_evaluation is not None:
                on_evaluation(curve)
        if progress is not None:
            progress.update(1)
    return OnlineRun("pebble", env_id, seed, asdict(config), curve, feedback, round(time.perf_counter() - started, 1), updates,
                     {"reward_accuracy": accuracy, "answered": len(data), "distinct_queries": len(asked)}, final, agent.actor)
