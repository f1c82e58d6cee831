"""Episodes as one ``.npz`` file plus a JSON list, every array in its own dtype: the artefacts sweep cells hand on.

A Minari dataset (:mod:`labcore.data.datasets`) stores actions in the action space's
float32, but the recorded log-densities are of the float64 actions the
behaviour policy drew; a cell that reads episodes back must see exactly what the
cell that made them saw, so this writer keeps every array as it is.
"""

from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path

import numpy as np

from labcore.sim.envs import EnvSpec
from labcore.sim.rollouts import Episode, EpisodeJob

STEP_ARRAYS = ("actions", "sampled_actions", "action_mean", "action_std", "log_prob", "rewards", "terminations", "truncations", "success")
"""Per-step fields (``T`` rows per episode); ``observations`` has ``T + 1``."""


def save_episodes(episodes: list[Episode], folder: str | Path, name: str = "episodes") -> None:
    """Write ``<name>.npz`` (arrays, concatenated) and ``<name>.json`` (labels, jobs, ids) into ``folder``."""
    if not episodes:
        raise ValueError("no episodes to save.")
    folder = Path(folder)
    np.savez(folder / f"{name}.npz", lengths=np.array([len(ep) for ep in episodes]),
             observations=np.concatenate([ep.observations for ep in episodes]),
             **{field: np.concatenate([getattr(ep, field) for ep in episodes]) for field in STEP_ARRAYS})
    meta = [{"policy_id": ep.policy_id, "episode_id": ep.episode_id, "job": asdict(ep.job)} for ep in episodes]
    (folder / f"{name}.json").write_text(json.dumps(meta))


def load_episodes(folder: str | Path, name: str = "episodes") -> list[Episode]:
    """What :func:`save_episodes` wrote, as the same episodes."""
    folder = Path(folder)
    arrays = np.load(folder / f"{name}.npz")
    meta = json.loads((folder / f"{name}.json").read_text())
    lengths = arrays["lengths"]
    if len(lengths) != len(meta):
        raise ValueError(f"{folder / name}: {len(lengths)} episodes of arrays but {len(meta)} of labels; make the artefact again.")
    cuts, obs_cuts = np.cumsum(lengths)[:-1], np.cumsum(lengths + 1)[:-1]
    split = {field: np.split(arrays[field], cuts) for field in STEP_ARRAYS}
    observations = np.split(arrays["observations"], obs_cuts)
    episodes = []
    for i, m in enumerate(meta):
        job = EpisodeJob(EnvSpec(**m["job"]["env"]), **{k: v for k, v in m["job"].items() if k != "env"})
        episodes.append(Episode(observations=observations[i], **{field: split[field][i] for field in STEP_ARRAYS}, policy_id=m["policy_id"],
                                job=job, episode_id=m["episode_id"]))
    return episodes
