import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from labcore.data.datasets import DatasetError, PreferencePair, load_dataset, save_dataset, write_pairs
from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

ENV = "metaworld/bin-picking-v3"


@pytest.fixture(scope="module")
def episodes():
    jobs = collection_jobs(ENV, 4, seed=3, max_episode_steps=12)
    return run_jobs(jobs, [PolicySpec("scripted", 0.3)], workers=1, progress=False)


def record():
    return {"env_id": ENV, "policy_ids": ["scripted/bin-picking-v3/noise=0.3"], "max_episode_steps": 12}


def test_stored_log_likelihood_is_the_gaussian_density(episodes):
    from labcore.sim.policies import scripted_policy

    expert = scripted_policy(ENV, 0.3)
    for ep in episodes:
        np.testing.assert_allclose(ep.log_prob, norm.logpdf(ep.sampled_actions, ep.action_mean, ep.action_std).sum(-1), rtol=1e-12)
        np.testing.assert_array_equal(ep.actions, np.clip(ep.sampled_actions, -1, 1))
        # the recorded mean is the scripted expert's action at the recorded observation
        recomputed = np.stack([expert.action_distribution(o)[0] for o in ep.observations[:-1]])
        np.testing.assert_allclose(ep.action_mean, recomputed)


def test_round_trip_is_exact(tmp_path, episodes):
    pairs = [PreferencePair(0, 0, 12, 1, 2, 10, 1.0), PreferencePair(2, 0, 5, 3, 0, 5, 0.5)]
    save_dataset(tmp_path / "d-v0", episodes, record(), pairs)
    back = load_dataset(tmp_path / "d-v0")
    assert back.pairs == pairs and back.policy_ids == record()["policy_ids"]
    for a, b in zip(episodes, back.episodes):
        for field in ("observations", "sampled_actions", "action_mean", "action_std", "log_prob", "rewards", "terminations", "truncations", "success"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        np.testing.assert_array_equal(a.actions.astype(np.float32), b.actions)
        assert a.job == b.job


def test_same_seed_same_dataset(episodes):
    again = run_jobs(collection_jobs(ENV, 4, seed=3, max_episode_steps=12), [PolicySpec("scripted", 0.3)], workers=2, progress=False)
    for a, b in zip(episodes, again):
        np.testing.assert_array_equal(a.sampled_actions, b.sampled_actions)
        np.testing.assert_array_equal(a.observations, b.observations)
    other = run_jobs(collection_jobs(ENV, 1, seed=4, max_episode_steps=12), [PolicySpec("scripted", 0.3)], workers=1, progress=False)
    assert not np.array_equal(other[0].sampled_actions, episodes[0].sampled_actions)


def test_inconsistent_episodes_are_refused(tmp_path, episodes):
    broken = dataclasses.replace(episodes[1], actions=episodes[1].actions[:, :2])  # wrong action size
    with pytest.raises(ValueError, match="actions has shape"):
        save_dataset(tmp_path / "d-v0", [episodes[0], broken], record())
    assert list(tmp_path.iterdir()) == []


def test_no_half_written_dataset(tmp_path, episodes, monkeypatch):
    import labcore.data.datasets as ds

    save_dataset(tmp_path / "d-v0", episodes[:2], record())
    before = load_dataset(tmp_path / "d-v0")

    def crash(*args, **kwargs):
        raise KeyboardInterrupt("interrupted while writing")

    monkeypatch.setattr(ds, "write_pairs", crash)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(tmp_path / "d-v0", episodes, record(), pairs=[], overwrite=True)
    # the old dataset is untouched and no temporary folder is left behind
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d-v0"]
    assert len(load_dataset(tmp_path / "d-v0").episodes) == len(before.episodes) == 2
    with pytest.raises(FileExistsError):
        save_dataset(tmp_path / "d-v0", episodes, record())


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda ep: dataclasses.replace(ep, observations=np.where(np.arange(ep.observations.size).reshape(ep.observations.shape) == 7, np.nan, ep.observations)), "NaN"),
        (lambda ep: dataclasses.replace(ep, rewards=np.full_like(ep.rewards, np.nan)), "rewards"),
        (lambda ep: dataclasses.replace(ep, action_mean=ep.action_mean * np.nan), "action_mean"),
    ],
)
def test_bad_episodes_rejected_on_load(tmp_path, episodes, change, message):
    save_dataset(tmp_path / "d-v0", [episodes[0], change(episodes[1])], record())
    with pytest.raises(DatasetError, match=message):
        load_dataset(tmp_path / "d-v0")


def test_mismatched_lengths_rejected_on_load(tmp_path, episodes):
    import h5py

    save_dataset(tmp_path / "d-v0", episodes, record())
    with h5py.File(tmp_path / "d-v0" / "data" / "main_data.hdf5", "r+") as f:
        short = f["episode_1/infos/log_prob"][:-1]
        del f["episode_1/infos/log_prob"]
        f["episode_1/infos/log_prob"] = short
    with pytest.raises(DatasetError, match="episode 1: infos\\['log_prob'\\] has length 11"):
        load_dataset(tmp_path / "d-v0")


@pytest.mark.parametrize(
    "rows, message",
    [
        ([PreferencePair(0, 0, 12, 1, 0, 12, 0.7)], "not one of"),
        ([PreferencePair(0, 0, 12, 9, 0, 12, 1.0)], "not in the dataset"),
        ([PreferencePair(0, 0, 13, 1, 0, 12, 1.0)], "not within"),
        ([PreferencePair(0, 5, 5, 1, 0, 12, 1.0)], "not within"),
    ],
)
def test_bad_pairs_rejected_on_load(tmp_path, episodes, rows, message):
    save_dataset(tmp_path / "d-v0", episodes, record())
    write_pairs(tmp_path / "d-v0" / "pairs.csv", rows)
    with pytest.raises(DatasetError, match=message):
        load_dataset(tmp_path / "d-v0")


def test_not_a_dataset(tmp_path):
    with pytest.raises(DatasetError, match="labcore collect"):
        load_dataset(tmp_path)


def test_minari_itself_lists_opens_and_rebuilds_the_environment_of_a_lab_dataset(tmp_path, monkeypatch, episodes):
    """Through Minari's own API and command line, not the lab's loader."""
    import subprocess
    import sys

    import minari

    from labcore.data.datasets import default_dataset_dir, minari_dataset_id
    from labcore.sim.envs import make_env

    monkeypatch.setenv("LAB_RUNS_DIR", str(tmp_path))
    folder = default_dataset_dir(ENV, "scripted-noise0_3")
    save_dataset(folder, episodes, record())
    dataset_id = minari_dataset_id(folder)
    assert dataset_id == "datasets/metaworld/bin-picking-v3/scripted-noise0_3-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    assert list(minari.list_local_datasets()) == [dataset_id]
    dataset = minari.load_dataset(dataset_id)
    assert dataset.total_episodes == len(episodes) and dataset.spec.dataset_id == dataset_id
    env = dataset.recover_environment()
    first = episodes[0].job.env
    ours = make_env(ENV, goal=first.goal, benchmark_seed=first.benchmark_seed, max_episode_steps=first.max_episode_steps)
    np.testing.assert_array_equal(env.reset(seed=episodes[0].job.seed)[0], ours.reset(seed=episodes[0].job.seed)[0])
    np.testing.assert_array_equal(env.reset(seed=episodes[0].job.seed)[0], episodes[0].observations[0])
    listed = subprocess.run([sys.executable, "-c", "from minari.cli import app; app()", "list", "local"], capture_output=True, text=True,
                            env=dict(__import__("os").environ, COLUMNS="250"), timeout=120)
    assert listed.returncode == 0 and "scripted-noise0_3-v0" in listed.stdout, listed.stdout + listed.stderr


def test_a_dataset_folder_needs_a_versioned_name(tmp_path, episodes):
    with pytest.raises(ValueError, match="demos-v0"):
        save_dataset(tmp_path / "demos", episodes, record())
    assert list(tmp_path.iterdir()) == []



def test_a_saved_dataset_stores_the_environments_true_observation_space(tmp_path, monkeypatch, episodes):
    """Minari keeps the space the environment declares (Meta-World's goal dimensions bounded, not [0, 0] or unbounded),
    and every stored observation lies inside it."""
    import minari

    from labcore.data.datasets import default_dataset_dir, minari_dataset_id
    from labcore.sim.envs import make_env

    monkeypatch.setenv("LAB_RUNS_DIR", str(tmp_path))
    folder = default_dataset_dir(ENV, "space")
    save_dataset(folder, episodes, record())
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset(minari_dataset_id(folder))
    declared = make_env(ENV, goal=episodes[0].job.env.goal).observation_space
    np.testing.assert_array_equal(dataset.observation_space.low, declared.low)
    np.testing.assert_array_equal(dataset.observation_space.high, declared.high)
    assert np.isfinite(dataset.observation_space.high[36:39]).all() and (dataset.observation_space.high[36:38] > 0).all()
    for episode in dataset.iterate_episodes():
        assert all(obs in dataset.observation_space for obs in episode.observations)
