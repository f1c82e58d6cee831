"""What every online preference learner of notebook 07 shares: the environment, its goals, evaluation, segments, curves.

An online learner acts in the environment, stores what it did, asks a teacher
about pairs of its own segments and learns as it goes. PEBBLE
(:mod:`labcore.pebble`) and online PPL / CPL (:mod:`labcore.online_ppl`)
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

from labcore.envs import GOALS_PER_SEED, EnvSpec, check_env_id, make_env, set_goal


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
    policy that acted: the segment's policy label), and the round that produced each."""

    length: int
    obs: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    true_rewards: list = field(default_factory=list)
    behaviour_log_prob: list = field(default_factory=list)
    round: list = field(default_factory=list)
    episode: list = field(default_factory=list)
    """The episode each segment was cut from (``-1`` for segments added one by one)."""
    slot: list = field(default_factory=list)
    """Its position in that episode: segment ``j`` covers steps ``j H .. (j + 1) H - 1``."""

    def add_episode(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, log_prob: np.ndarray, round_index: int,
                    episode_index: int = -1) -> int:
        """Cut one episode (``obs [T, d]`` of the states acted in, ``actions [T, A]``, ``rewards [T]``, ``log_prob [T]``) into
        consecutive non-overlapping segments; a shorter tail is dropped. Returns how many were added."""
        T = len(actions)
        if not (len(obs) == len(rewards) == len(log_prob) == T):
            raise ValueError(f"an episode's arrays must have one entry per step; got {len(obs)}, {T}, {len(rewards)}, {len(log_prob)}.")
        added = 0
        for start in range(0, T - self.length + 1, self.length):
            stop = start + self.length
            self.obs.append(np.asarray(obs[start:stop], np.float32))
            self.actions.append(np.asarray(actions[start:stop], np.float32))
            self.true_rewards.append(np.asarray(rewards[start:stop], np.float64))
            self.behaviour_log_prob.append(np.asarray(log_prob[start:stop], np.float64))
            self.round.append(round_index)
            self.episode.append(episode_index)
            self.slot.append(start // self.length)
            added += 1
        return added

    def add_segment(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray, log_prob: np.ndarray, round_index: int = 0) -> int:
        """Add one segment of exactly ``length`` steps; returns its index."""
        if not (len(obs) == len(actions) == len(rewards) == len(log_prob) == self.length):
            raise ValueError(f"a segment needs {self.length} steps in every array; got {len(obs)}, {len(actions)}, {len(rewards)}, {len(log_prob)}.")
        self.add_episode(obs, actions, rewards, log_prob, round_index)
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


def segments_of_pairs(episodes, pairs) -> tuple[SegmentStore, np.ndarray]:
    """The segments a :class:`labcore.labels.SegmentPairs` names, cut from their :class:`labcore.rollouts.Episode` s into a
    new store (executed actions, rewards, behaviour log-densities), and ``[P, 2]`` indices into it, one row per pair."""
    store, index = SegmentStore(int(pairs.length)), []
    for episode_ids, starts in zip(pairs.episode, pairs.start):
        row = []
        for e, s in zip(episode_ids, starts):
            ep, window = episodes[int(e)], slice(int(s), int(s) + int(pairs.length))
            row.append(store.add_segment(ep.observations[window], ep.actions[window], ep.rewards[window], ep.log_prob[window]))
        index.append(row)
    return store, np.asarray(index, dtype=int)


def twin_pairs(store: SegmentStore, current_round: int, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` pairs of this round's segments that share their situation: the same slot of two *twin* episodes
    (episodes ``2k`` and ``2k + 1``, which start from the same goal and initial state); ``[n, 2]`` indices, each pair
    in random order."""
    groups: dict[tuple[int, int], list[int]] = {}
    for i in store.indices("latest", current_round):
        if store.episode[i] >= 0:
            groups.setdefault((store.episode[i] // 2, store.slot[i]), []).append(int(i))
    twins = [sorted(g) for _, g in sorted(groups.items()) if len(g) == 2]
    if not twins:
        raise ValueError("no twin segments in this round: twin pairing needs an even number of episodes per round.")
    chosen = np.asarray(twins)[rng.integers(0, len(twins), size=n)]
    swap = rng.random(n) < 0.5
    return np.where(swap[:, None], chosen[:, ::-1], chosen)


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

    def add(self, env_steps: int, queries: int, evaluation: Evaluation, wall_s: float) -> None:
        self.env_steps.append(int(env_steps))
        self.queries.append(int(queries))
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
    """The final policy (a :class:`labcore.sac.SquashedGaussianActor`; not part of :meth:`to_dict`)."""

    def to_dict(self) -> dict:
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "actor"}
        out["curve"] = self.curve.to_dict()
        out["final_successes"] = [bool(x) for x in self.final_successes]
        return out
