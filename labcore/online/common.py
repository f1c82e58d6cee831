"""What every online preference learner of notebook 07 shares: the environment, its goals, evaluation, segments, curves.

An online learner acts in the environment, stores what it did, asks a teacher
about pairs of its own segments and learns as it goes. PEBBLE
(:mod:`labcore.online.pebble`) and online PPL / CPL (:mod:`labcore.online.contrastive`)
differ in how they learn; they share

* the goal schedule: training episode ``i`` on Meta-World uses goal ``i mod 50``
  of benchmark seed 0 (PEBBLE's Meta-World runs draw a new goal every reset),
  evaluation the first goals of benchmark seed 1, which training never sees;
  on dm_control the task's own random initial state, seeded per episode;
* :func:`evaluate_actor`: deterministic episodes (the squashed mean action), success and true return;
* :class:`SegmentStore`: fixed-length segments cut from the learner's episodes,
  with the true rewards the scripted teacher reads and, for PPL, the exact
  log-density of each executed action under the policy that acted (its label);
* :class:`LearningCurve`: success and return against environment steps and teacher queries, and
  :class:`OnlineRun`, what every run returns.

Nothing here knows which objective learns.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np

from labcore.sim.envs import GOALS_PER_SEED, EnvSpec, check_env_id, make_env, set_goal


def training_env_kwargs(env_id: str, episode: int) -> dict:
    """``make_env`` keyword arguments of training episode ``episode`` (see the module docstring)."""
    simulator, _ = check_env_id(env_id)
    if simulator == "metaworld":
        return {"goal": episode % GOALS_PER_SEED, "benchmark_seed": 0}
    return {"goal": 0}


def evaluation_env_kwargs(env_id: str, episode: int) -> dict:
    """``make_env`` keyword arguments of evaluation episode ``episode``: goals training never uses."""
    simulator, _ = check_env_id(env_id)
    if simulator == "metaworld":
        return {"goal": episode % GOALS_PER_SEED, "benchmark_seed": 1}
    return {"goal": 0}


class GoalEnvironments:
    """One environment per simulator task, re-targeted between episodes (building a Meta-World one costs ~0.1 s)."""

    def __init__(self, env_id: str, max_episode_steps: int):
        self.env_id, self.max_episode_steps = env_id, max_episode_steps
        self.simulator, _ = check_env_id(env_id)
        self._env = make_env(env_id, max_episode_steps=max_episode_steps)

    def reset(self, goal: int, benchmark_seed: int = 0, seed: int | None = None) -> np.ndarray:
        """Reset onto ``goal`` (Meta-World) or with ``seed`` (dm_control's random initial state); returns the observation."""
        set_goal(self._env, EnvSpec(self.env_id, goal=goal, benchmark_seed=benchmark_seed, max_episode_steps=self.max_episode_steps))
        obs, _ = self._env.reset(seed=seed)
        return np.asarray(obs, dtype=np.float64)

    def step(self, action: np.ndarray):
        return self._env.step(action)

    @property
    def observation_size(self) -> int:
        return int(self._env.observation_space.shape[0])

    @property
    def action_size(self) -> int:
        return int(self._env.action_space.shape[0])


def episode_seed(seed: int, role: str, episode: int) -> int:
    """The reset seed of episode ``episode`` of a run with ``seed``: training and evaluation never share one."""
    return int(np.random.SeedSequence([seed, {"train": 0, "eval": 1}[role], episode]).generate_state(1)[0])


@dataclass(frozen=True)
class Evaluation:
    """Deterministic episodes of one policy."""

    success: float
    """Share of episodes with ``info['success']`` at some step."""
    mean_return: float
    """Mean undiscounted true return."""
    successes: tuple[bool, ...]
    """Each episode's success, for intervals."""


def evaluate_actor(envs: GoalEnvironments, actor, episodes: int, seed: int, rng_seed: int = 0) -> Evaluation:
    """Run ``episodes`` deterministic episodes of ``actor`` (``act(obs, rng, deterministic=True)``) on the evaluation goals."""
    rng = np.random.default_rng(rng_seed)  # unused by deterministic actions; passed because act() takes one
    successes, returns = [], []
    for k in range(episodes):
        kwargs = evaluation_env_kwargs(envs.env_id, k)
        obs = envs.reset(kwargs["goal"], kwargs.get("benchmark_seed", 0), seed=episode_seed(seed, "eval", k))
        total, success = 0.0, False
        for _ in range(envs.max_episode_steps):
            action, _ = actor.act(obs, rng, deterministic=True)
            obs, reward, terminated, truncated, info = envs.step(action)
            total += float(reward)
            success = success or bool(info.get("success", False))
            if terminated or truncated:
                break
        successes.append(success)
        returns.append(total)
    return Evaluation(float(np.mean(successes)), float(np.mean(returns)), tuple(successes))


@dataclass
class SegmentStore:
    """Segments of ``length`` steps cut from the learner's episodes: ``obs [N, H, obs_dim]``, ``actions [N, H, A]``,
    ``true_rewards [N, H]``, ``behaviour_log_prob [N, H]`` (the exact log-density of each executed action under the
    policy that acted), ``label_mean`` and ``label_std [N, H, A]`` (that policy's pre-tanh Gaussian at each state: the
    segment's policy label as a distribution, NaN where only the log-density is known), and the round that produced each."""

    length: int
    obs: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    true_rewards: list = field(default_factory=list)
    behaviour_log_prob: list = field(default_factory=list)
    label_mean: list = field(default_factory=list)
    label_std: list = field(default_factory=list)
    round: list = field(default_factory=list)
    episode: list = field(default_factory=list)
    """The episode each segment was cut from (``-1`` for segments added one by one)."""
    slot: list = field(default_factory=list)
    """Its position in that episode: segment ``j`` covers steps ``j H .. (j + 1) H - 1``."""

    def add_episode(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, log_prob: np.ndarray, round_index: int,
                    episode_index: int = -1, label_mean: np.ndarray | None = None, label_std: np.ndarray | None = None) -> int:
        """Cut one episode (``obs [T, d]`` of the states acted in, ``actions [T, A]``, ``rewards [T]``, ``log_prob [T]``,
        and the acting policy's pre-tanh ``label_mean``, ``label_std [T, A]`` if known) into consecutive non-overlapping
        segments; a shorter tail is dropped. Returns how many were added."""
        T = len(actions)
        if not (len(obs) == len(rewards) == len(log_prob) == T):
            raise ValueError(f"an episode's arrays must have one entry per step; got {len(obs)}, {T}, {len(rewards)}, {len(log_prob)}.")
        unknown = np.full(np.shape(actions), np.nan)
        label_mean = unknown if label_mean is None else np.asarray(label_mean, np.float64)
        label_std = unknown if label_std is None else np.asarray(label_std, np.float64)
        if label_mean.shape != np.shape(actions) or label_std.shape != np.shape(actions):
            raise ValueError(f"label_mean and label_std must be [T, A] like the actions {np.shape(actions)}; got {label_mean.shape}, {label_std.shape}.")
        if np.any(label_std <= 0):
            raise ValueError("label_std must be positive (NaN where unknown).")
        added = 0
        for start in range(0, T - self.length + 1, self.length):
            stop = start + self.length
            self.obs.append(np.asarray(obs[start:stop], np.float32))
            self.actions.append(np.asarray(actions[start:stop], np.float32))
            self.true_rewards.append(np.asarray(rewards[start:stop], np.float64))
            self.behaviour_log_prob.append(np.asarray(log_prob[start:stop], np.float64))
            self.label_mean.append(label_mean[start:stop])
            self.label_std.append(label_std[start:stop])
            self.round.append(round_index)
            self.episode.append(episode_index)
            self.slot.append(start // self.length)
            added += 1
        return added

    def add_segment(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, log_prob: np.ndarray, round_index: int = 0,
                    label_mean: np.ndarray | None = None, label_std: np.ndarray | None = None) -> int:
        """Add one segment of exactly ``length`` steps; returns its index."""
        if not (len(obs) == len(actions) == len(rewards) == len(log_prob) == self.length):
            raise ValueError(f"a segment needs {self.length} steps in every array; got {len(obs)}, {len(actions)}, {len(rewards)}, {len(log_prob)}.")
        self.add_episode(obs, actions, rewards, log_prob, round_index, label_mean=label_mean, label_std=label_std)
        return len(self) - 1

    def __len__(self) -> int:
        return len(self.obs)

    def indices(self, rounds: str, current_round: int) -> np.ndarray:
        """Segments to query from: ``'latest'`` (this round's) or ``'all'``."""
        if rounds == "all":
            return np.arange(len(self))
        if rounds == "latest":
            return np.flatnonzero(np.asarray(self.round) == current_round)
        raise ValueError(f"query segments from 'latest' or 'all'; got {rounds!r}.")


def segments_of_pairs(episodes, pairs, squashed_gaussian_labels: bool = False) -> tuple[SegmentStore, np.ndarray]:
    """The segments a :class:`labcore.data.labels.SegmentPairs` names, cut from their :class:`labcore.sim.rollouts.Episode` s into a
    new store (executed actions, rewards, behaviour log-densities), and ``[P, 2]`` indices into it, one row per pair.
    ``squashed_gaussian_labels``: the episodes were played by squashed-Gaussian policies (an online learner's own
    actor), so each step's recorded mean and std are the label's pre-tanh Gaussian; otherwise the label's distribution
    is left unknown (a mixture's or a clipped Gaussian's mean and std are not a squashed Gaussian's)."""
    store, index = SegmentStore(int(pairs.length)), []
    for episode_ids, starts in zip(pairs.episode, pairs.start):
        row = []
        for e, s in zip(episode_ids, starts):
            ep, window = episodes[int(e)], slice(int(s), int(s) + int(pairs.length))
            label = dict(label_mean=ep.action_mean[window], label_std=ep.action_std[window]) if squashed_gaussian_labels else {}
            row.append(store.add_segment(ep.observations[window], ep.actions[window], ep.rewards[window], ep.log_prob[window], **label))
        index.append(row)
    return store, np.asarray(index, dtype=int)


def twin_pairs(store: SegmentStore, current_round: int, n: int, rng: np.random.Generator, distinct: bool = False) -> np.ndarray:
    """``n`` pairs of this round's segments that share their situation: the same slot of two *twin* episodes
    (episodes ``2k`` and ``2k + 1``, which start from the same goal and initial state); ``[n, 2]`` indices, each pair
    in random order. ``distinct``: no pair twice (drawn without replacement; more than the round's twin groups is an
    error), so that ``n`` queries are ``n`` different questions; otherwise drawn with replacement."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i in store.indices("latest", current_round):
        if store.episode[i] >= 0:
            groups.setdefault((store.episode[i] // 2, store.slot[i]), []).append(int(i))
    twins = [sorted(g) for _, g in sorted(groups.items()) if len(g) == 2]
    if not twins:
        raise ValueError("no twin segments in this round: twin pairing needs an even number of episodes per round.")
    if distinct and n > len(twins):
        raise ValueError(f"{n} distinct twin queries asked of a round with {len(twins)} twin groups; ask fewer per round or collect more "
                         "episodes per round.")
    pick = rng.choice(len(twins), size=n, replace=False) if distinct else rng.integers(0, len(twins), size=n)
    chosen = np.asarray(twins)[pick]
    swap = rng.random(n) < 0.5
    return np.where(swap[:, None], chosen[:, ::-1], chosen)


def twin_groups_per_round(episodes_per_round: int, max_episode_steps: int, segment: int) -> int:
    """How many distinct twin queries one round can ask: twin pairs of episodes times segment slots per episode."""
    return (episodes_per_round // 2) * (max_episode_steps // segment)


def distinct_pairs(candidates: np.ndarray, n: int, rng: np.random.Generator, asked: set | None = None) -> np.ndarray:
    """``n`` pairs of distinct segments from ``candidates``, no two the same unordered pair and none in ``asked`` (a set of
    ``(i, j)`` with ``i < j``, updated in place): uniform over the pairs not yet asked; ``[n, 2]`` indices in random order."""
    candidates = np.asarray(candidates)
    asked = set() if asked is None else asked
    m = len(candidates)
    members = set(candidates.tolist())
    free = m * (m - 1) // 2 - sum(1 for i, j in asked if i in members and j in members)
    if n > free:
        raise ValueError(f"{n} new pairs asked of {m} segments with {free} pairs not yet asked.")
    out: list[tuple[int, int]] = []
    while len(out) < n:
        i, j = rng.choice(candidates, size=2, replace=False)
        key = (int(min(i, j)), int(max(i, j)))
        if key not in asked:
            asked.add(key)
            out.append((int(i), int(j)))
    return np.asarray(out, dtype=int).reshape(n, 2)


def uniform_pairs(candidates: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs of distinct segments drawn uniformly from ``candidates``: ``[n, 2]`` indices."""
    if len(candidates) < 2:
        raise ValueError(f"need at least two segments to form a query; have {len(candidates)}.")
    first = rng.choice(candidates, size=n)
    second = rng.choice(candidates, size=n)
    clash = first == second
    while clash.any():  # redraw only the self-pairs, so the draw stays uniform over distinct pairs
        second[clash] = rng.choice(candidates, size=int(clash.sum()))
        clash = first == second
    return np.stack([first, second], axis=1)


@dataclass
class LearningCurve:
    """One run's evaluations: parallel lists, one entry per evaluation."""

    env_steps: list[int] = field(default_factory=list)
    queries: list[int] = field(default_factory=list)
    success: list[float] = field(default_factory=list)
    mean_return: list[float] = field(default_factory=list)
    wall_s: list[float] = field(default_factory=list)
    distinct_queries: list[int] = field(default_factory=list)
    """Distinct pairs asked so far at each evaluation (a pair asked twice counts once; empty in records made before it
    was counted)."""

    def add(self, env_steps: int, queries: int, evaluation: Evaluation, wall_s: float, distinct_queries: int | None = None) -> None:
        self.env_steps.append(int(env_steps))
        self.queries.append(int(queries))
        if distinct_queries is not None:
            self.distinct_queries.append(int(distinct_queries))
        self.success.append(evaluation.success)
        self.mean_return.append(evaluation.mean_return)
        self.wall_s.append(round(float(wall_s), 2))

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class OnlineRun:
    """What an online run returns: its curve, the feedback it used and its costs."""

    method: str
    env_id: str
    seed: int
    config: dict
    curve: LearningCurve
    queries: int
    wall_s: float
    updates: int
    notes: dict = field(default_factory=dict)
    final_successes: tuple[bool, ...] = ()
    """Each episode's success at the last evaluation."""
    actor: object = None
    """The final policy (a :class:`labcore.online.sac.SquashedGaussianActor`; not part of :meth:`to_dict`)."""

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "actor"}
        out["curve"] = self.curve.to_dict()
        out["final_successes"] = [bool(x) for x in self.final_successes]
        return out
