"""Policy-labelled datasets on disk: Minari episodes plus a companion table of preference pairs.

Layout of a dataset folder ``DIR``::

    DIR/data/main_data.hdf5, DIR/data/metadata.json   the Minari dataset (episodes)
    DIR/collection.json                                how it was made (env, policies, seed, ...)
    DIR/pairs.csv                                      optional preference pairs over segments

Each Minari episode stores observations ``[T+1]``, the executed actions
``[T]``, rewards, terminations and truncations, and in ``infos``: ``success``,
``policy_index`` (into ``collection.json``'s list of policy labels),
``log_prob`` (of the sampled action under the behaviour policy),
``sampled_action``, ``action_mean`` and ``action_std``, plus the episode's
``goal``, ``benchmark_seed`` and ``seed``, repeated per step.

Each folder is also a Minari dataset that Minari's own API recognises: its id
is the folder's path under the runs directory (``runs/`` or ``$LAB_RUNS_DIR``),
for example ``datasets/metaworld/bin-picking-v3/scripted-v0`` for the folder
:func:`default_dataset_dir` gives, so with ``MINARI_DATASETS_PATH=runs``
``minari list local`` lists it and ``minari.load_dataset(id)`` opens it; a folder
outside the runs directory has its own name as id (open it with
``MINARI_DATASETS_PATH`` set to the folder above). Minari ids end in a version,
so a dataset folder's name must too (``demos-v0``). The environment spec is
stored as well (:func:`labcore.sim.envs.gymnasium_spec`), so
``MinariDataset.recover_environment()`` builds the lab's environment.

Reading never unpickles anything: episodes are HDF5 arrays, the records JSON
and the pairs CSV, so a dataset someone sends cannot run code when loaded
(checkpoints are read with ``torch.load(weights_only=True)`` for the same reason).

Writes go to a temporary folder beside ``DIR`` that is renamed into place at
the end, so an interrupted collection never leaves a half-written dataset.
Loading checks every field and raises :class:`DatasetError` naming the
problem (NaN, mismatched lengths, labels outside {0, 0.5, 1}, pairs that point
at missing episodes or steps).
"""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

import labcore
from labcore.core.atomic import atomic_path
from labcore.core.paths import runs_dir, runs_root
from labcore.sim.envs import EnvSpec, check_env_id, gymnasium_spec, make_env
from labcore.sim.rollouts import Episode, EpisodeJob

PAIR_COLUMNS = ("episode_a", "start_a", "end_a", "episode_b", "start_b", "end_b", "label")
ALLOWED_LABELS = (0.0, 0.5, 1.0)


class DatasetError(ValueError):
    """A dataset on disk is malformed; the message says what and where."""


@dataclass(frozen=True)
class PreferencePair:
    """Segment ``a`` versus segment ``b``; steps ``[start, end)`` of an episode."""

    episode_a: int
    start_a: int
    end_a: int
    episode_b: int
    start_b: int
    end_b: int
    label: float
    """1: ``a`` preferred, 0: ``b`` preferred, 0.5: equally good."""


@dataclass
class PolicyLabelledDataset:
    """Episodes, their collection record, and optional preference pairs."""

    episodes: list[Episode]
    collection: dict
    pairs: list[PreferencePair]

    @property
    def policy_ids(self) -> list[str]:
        return list(self.collection["policy_ids"])


_DATASET_NAME = re.compile(r"[-_\w]+-v\d+")
_NAMESPACE_PART = re.compile(r"[-_\w]+")


def default_dataset_dir(env_id: str, kind: str, version: int = 0) -> Path:
    """``runs/datasets/<env_id>/<kind>-v<version>``: a folder whose Minari id names environment, kind and version."""
    check_env_id(env_id)
    if not _NAMESPACE_PART.fullmatch(kind):
        raise ValueError(f"dataset kind {kind!r} may hold only letters, digits, '-' and '_' (it becomes part of a Minari id).")
    return runs_dir("datasets", *env_id.split("/")) / f"{kind}-v{int(version)}"


def minari_dataset_id(out_dir: str | os.PathLike) -> str:
    """The Minari id of the dataset folder ``out_dir``: its path under the runs directory, else its name."""
    out_dir = Path(out_dir).resolve()
    if not _DATASET_NAME.fullmatch(out_dir.name):
        suggestion = re.sub(r"[^-_\w]", "_", out_dir.name) + "-v0"
        raise ValueError(f"dataset folder {out_dir.name!r} must be named like 'demos-v0': Minari ids end in a version "
                         f"and hold only letters, digits, '-' and '_'; e.g. {out_dir.with_name(suggestion)}.")
    try:
        parts = out_dir.relative_to(runs_root().resolve()).parts
    except ValueError:
        return out_dir.name
    return "/".join(parts) if all(_NAMESPACE_PART.fullmatch(p) for p in parts) else out_dir.name


def check_can_write_dataset(out_dir: str | os.PathLike, overwrite: bool = False) -> None:
    """Raise ``FileExistsError`` if ``out_dir`` exists and may not be replaced (checked before collecting anything)."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir} already exists; choose another --out or pass --overwrite (overwrite=True).")


def _atomic_dir(out_dir: Path, overwrite: bool):
    out_dir = Path(out_dir)
    check_can_write_dataset(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.tmp-"))
    tmp.chmod(0o755)  # mkdtemp makes it private; a dataset folder should be readable like any other
    return tmp


def _finish(tmp: Path, out_dir: Path) -> None:
    if out_dir.exists():
        backup = Path(tempfile.mkdtemp(dir=out_dir.parent, prefix=f".{out_dir.name}.old-"))
        os.replace(out_dir, backup / "old")
        os.replace(tmp, out_dir)
        shutil.rmtree(backup)
    else:
        os.replace(tmp, out_dir)


def _observation_space(env_spec, obs_dim: int) -> gym.spaces.Box:
    """The environment's own observation space (what Minari stores with the data), checked against the episodes."""
    env = make_env(**env_spec.kwargs)
    try:
        space = env.observation_space
    finally:
        env.close()
    if space.shape != (obs_dim,):
        raise DatasetError(f"the episodes have {obs_dim}-d observations but {env_spec.id} observes {space.shape}; "
                           "collect them from this environment.")
    return space


def _episode_buffer(ep: Episode, index: int):
    from minari.data_collector import EpisodeBuffer

    T = len(ep)
    policy_index = np.full(T, ep.job.policy_index, dtype=np.int64)
    infos = {
        "success": ep.success.astype(bool),
        "policy_index": policy_index,
        "log_prob": ep.log_prob.astype(np.float64),
        "sampled_action": ep.sampled_actions.astype(np.float64),
        "action_mean": ep.action_mean.astype(np.float64),
        "action_std": ep.action_std.astype(np.float64),
        "goal": np.full(T, ep.job.env.goal, dtype=np.int64),
        "benchmark_seed": np.full(T, ep.job.env.benchmark_seed, dtype=np.int64),
        "seed": np.full(T, ep.job.seed, dtype=np.int64),
        "deterministic": np.full(T, ep.job.deterministic, dtype=bool),
    }
    return EpisodeBuffer(
        id=index, seed=None, observations=ep.observations.astype(np.float64), actions=ep.actions.astype(np.float32),
        rewards=ep.rewards.astype(np.float64), terminations=ep.terminations.astype(bool),
        truncations=ep.truncations.astype(bool), infos=infos,
    )


def save_dataset(
    out_dir: str | os.PathLike, episodes: list[Episode], collection: dict, pairs: list[PreferencePair] | None = None,
    overwrite: bool = False,
) -> Path:
    """Write ``episodes`` (and ``pairs``) to ``out_dir`` atomically; returns the folder.

    ``collection`` must hold at least ``env_id`` and ``policy_ids`` (the label of
    each policy index); the library version and counts are added.
    """
    import minari

    if not episodes:
        raise ValueError("refusing to write an empty dataset.")
    _check_before_saving(episodes)
    for key in ("env_id", "policy_ids"):
        if key not in collection:
            raise ValueError(f"collection record needs {key!r}.")
    out_dir = Path(out_dir).resolve()  # Minari needs an absolute root
    dataset_id = minari_dataset_id(out_dir)
    check_env_id(collection["env_id"])
    first = episodes[0].job.env
    env_spec = gymnasium_spec(EnvSpec(collection["env_id"], goal=first.goal, benchmark_seed=first.benchmark_seed,
                                      max_episode_steps=int(collection.get("max_episode_steps", first.max_episode_steps))))
    tmp = _atomic_dir(out_dir, overwrite)
    try:
        obs_dim, act_dim = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
        minari_root = tmp / "minari"
        old = os.environ.get("MINARI_DATASETS_PATH")
        os.environ["MINARI_DATASETS_PATH"] = str(minari_root)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)  # Minari nags about optional metadata fields
                minari.create_dataset_from_buffers(
                    dataset_id, [_episode_buffer(ep, i) for i, ep in enumerate(episodes)], env=env_spec,
                    observation_space=_observation_space(env_spec, obs_dim),
                    action_space=gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32),
                    algorithm_name=str(collection.get("kind", "collection")), author="labcore",
                    description=f"{collection['env_id']} rollouts with policy labels (labcore {labcore.__version__})",
                )
        finally:
            if old is None:
                os.environ.pop("MINARI_DATASETS_PATH", None)
            else:
                os.environ["MINARI_DATASETS_PATH"] = old
        os.replace(minari_root.joinpath(*dataset_id.split("/")) / "data", tmp / "data")
        shutil.rmtree(minari_root)
        record = dict(collection, minari_dataset_id=dataset_id, labcore_version=labcore.__version__, episodes=len(episodes), steps=int(sum(len(e) for e in episodes)))
        (tmp / "collection.json").write_text(json.dumps(record, indent=2, default=str))
        if pairs is not None:
            write_pairs(tmp / "pairs.csv", pairs)
        _finish(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def _check_before_saving(episodes: list[Episode]) -> None:
    obs_dim, act_dim = episodes[0].observations.shape[1], episodes[0].actions.shape[1]
    for k, ep in enumerate(episodes):
        T = len(ep.rewards)
        shapes = {
            "observations": (ep.observations.shape, (T + 1, obs_dim)),
            "actions": (ep.actions.shape, (T, act_dim)),
            "sampled_actions": (ep.sampled_actions.shape, (T, act_dim)),
            "action_mean": (ep.action_mean.shape, (T, act_dim)),
            "action_std": (ep.action_std.shape, (T, act_dim)),
            "log_prob": (ep.log_prob.shape, (T,)),
            "success": (ep.success.shape, (T,)),
            "terminations": (ep.terminations.shape, (T,)),
            "truncations": (ep.truncations.shape, (T,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise ValueError(f"episode {k}: {name} has shape {got}, expected {want}; nothing was written.")


def write_pairs(path: str | os.PathLike, pairs: list[PreferencePair]) -> None:
    """Write the pairs table through a temporary file and a rename."""
    with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(PAIR_COLUMNS)
        for p in pairs:
            writer.writerow([getattr(p, c) for c in PAIR_COLUMNS])


def _fail(where: str, what: str) -> DatasetError:
    return DatasetError(f"{where}: {what}")


def _check_episode(ep_data, where: str, obs_dim: int | None) -> None:
    T = len(ep_data.rewards)
    if T < 1:
        raise _fail(where, "episode has no steps")
    checks = {
        "observations": (ep_data.observations, T + 1),
        "actions": (ep_data.actions, T),
        "terminations": (ep_data.terminations, T),
        "truncations": (ep_data.truncations, T),
    }
    for name in ("success", "policy_index", "log_prob", "sampled_action", "action_mean", "action_std"):
        if name not in ep_data.infos:
            raise _fail(where, f"infos has no {name!r} field (not a policy-labelled labcore dataset)")
        checks[f"infos[{name!r}]"] = (ep_data.infos[name], T)
    for name, (arr, n) in checks.items():
        if len(arr) != n:
            raise _fail(where, f"{name} has length {len(arr)} but the episode has {T} steps (expected {n})")
    for name in ("observations", "actions"):
        if not np.all(np.isfinite(getattr(ep_data, name))):
            raise _fail(where, f"{name} contain NaN or infinite values")
    if not np.all(np.isfinite(ep_data.rewards)):
        raise _fail(where, "rewards contain NaN or infinite values")
    for name in ("sampled_action", "action_mean", "action_std"):
        if not np.all(np.isfinite(ep_data.infos[name])):
            raise _fail(where, f"infos[{name!r}] contains NaN or infinite values")
    if np.any(np.isnan(ep_data.infos["log_prob"])):
        raise _fail(where, "infos['log_prob'] contains NaN")
    if obs_dim is not None and ep_data.observations.shape[1] != obs_dim:
        raise _fail(where, f"observations have {ep_data.observations.shape[1]} features, the dataset declares {obs_dim}")


_RECOLLECT = "the file is damaged or not the lab's; collect the dataset again with `python -m labcore collect ... --overwrite`"


def _read_collection(path: Path) -> dict:
    file = path / "collection.json"
    try:
        collection = json.loads(file.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as err:
        raise _fail(str(file), f"not valid JSON ({err}); {_RECOLLECT}") from None
    if not isinstance(collection, dict):
        raise _fail(str(file), f"must hold a JSON object, found {type(collection).__name__}; {_RECOLLECT}")
    policy_ids = collection.get("policy_ids")
    if not isinstance(policy_ids, list) or not policy_ids:
        raise _fail(str(file), f"needs a non-empty list 'policy_ids'; {_RECOLLECT}")
    if not isinstance(collection.get("env_id"), str):
        raise _fail(str(file), f"needs the environment id 'env_id'; {_RECOLLECT}")
    return collection


def load_dataset(path: str | os.PathLike) -> PolicyLabelledDataset:
    """Read a folder written by :func:`save_dataset`, checking every field.

    Any damage (a truncated or corrupted HDF5 file, malformed JSON or CSV, a
    missing field) raises :class:`DatasetError` naming the file, never a raw
    h5py or JSON traceback; nothing in the folder is changed.
    """
    import minari

    path = Path(path)
    if not (path / "data" / "main_data.hdf5").is_file() or not (path / "collection.json").is_file():
        raise DatasetError(f"{path} is not a labcore dataset folder (needs data/main_data.hdf5 and collection.json); create one with `python -m labcore collect`.")
    collection = _read_collection(path)
    hdf5 = path / "data" / "main_data.hdf5"
    episodes = []
    try:
        data = minari.MinariDataset(path / "data")
        obs_dim = data.observation_space.shape[0]
        for ep in data.iterate_episodes():
            where = f"{path} episode {ep.id}"
            _check_episode(ep, where, obs_dim)
            episodes.append(_episode_from_minari(ep, collection, where))
    except DatasetError:
        raise
    except Exception as err:  # noqa: BLE001 - h5py raises OSError, KeyError or ValueError; Minari TypeError or JSON errors
        raise _fail(str(hdf5), f"could not be read as a Minari dataset ({type(err).__name__}: {err}); {_RECOLLECT}") from None
    if not episodes:
        raise _fail(str(hdf5), f"holds no episodes; {_RECOLLECT}")
    pairs = read_pairs(path / "pairs.csv", episodes) if (path / "pairs.csv").exists() else []
    return PolicyLabelledDataset(episodes=episodes, collection=collection, pairs=pairs)


def _episode_from_minari(ep, collection: dict, where: str) -> Episode:
    policy_ids = collection["policy_ids"]
    info = ep.infos
    index = int(info["policy_index"][0])
    if not np.all(info["policy_index"] == index) or not (0 <= index < len(policy_ids)):
        raise _fail(where, f"policy_index must be constant and within 0..{len(policy_ids) - 1}")
    env = EnvSpec(collection["env_id"], goal=int(info["goal"][0]), benchmark_seed=int(info["benchmark_seed"][0]),
                  max_episode_steps=int(collection.get("max_episode_steps", 150)))
    job = EpisodeJob(env, seed=int(info["seed"][0]), policy_index=index, deterministic=bool(info["deterministic"][0]))
    return Episode(
        observations=np.asarray(ep.observations, np.float64), actions=np.asarray(ep.actions, np.float64),
        sampled_actions=np.asarray(info["sampled_action"]), action_mean=np.asarray(info["action_mean"]),
        action_std=np.asarray(info["action_std"]), log_prob=np.asarray(info["log_prob"]),
        rewards=np.asarray(ep.rewards, np.float64), terminations=np.asarray(ep.terminations, bool),
        truncations=np.asarray(ep.truncations, bool), success=np.asarray(info["success"], bool),
        policy_id=policy_ids[index], job=job, episode_id=int(ep.id),
    )


def read_pairs(path: str | os.PathLike, episodes: list[Episode]) -> list[PreferencePair]:
    """Read and check a pairs table against the episodes it references."""
    lengths = {ep.episode_id: len(ep) for ep in episodes}
    try:
        return _read_pair_rows(path, lengths)
    except (UnicodeDecodeError, csv.Error) as err:
        raise _fail(str(path), f"is not a readable CSV table ({type(err).__name__}: {err}); write it with labcore.data.datasets.write_pairs") from None


def _read_pair_rows(path: str | os.PathLike, lengths: dict[int, int]) -> list[PreferencePair]:
    pairs = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or tuple(header) != PAIR_COLUMNS:
            raise _fail(str(path), f"header must be {','.join(PAIR_COLUMNS)}; got {header}")
        for line, row in enumerate(reader, start=2):
            where = f"{path} line {line}"
            if len(row) != len(PAIR_COLUMNS):
                raise _fail(where, f"expected {len(PAIR_COLUMNS)} columns, got {len(row)}")
            try:
                ints = [int(x) for x in row[:6]]
                label = float(row[6])
            except ValueError as err:
                raise _fail(where, f"not a number: {err}") from None
            if label not in ALLOWED_LABELS:
                raise _fail(where, f"label {label} is not one of 0, 0.5, 1")
            for ep_id, start, end, side in ((ints[0], ints[1], ints[2], "a"), (ints[3], ints[4], ints[5], "b")):
                if ep_id not in lengths:
                    raise _fail(where, f"episode_{side} = {ep_id} is not in the dataset")
                if not (0 <= start < end <= lengths[ep_id]):
                    raise _fail(where, f"segment {side} [{start}, {end}) is not within episode {ep_id}'s {lengths[ep_id]} steps")
            pairs.append(PreferencePair(*ints, label))
    return pairs
