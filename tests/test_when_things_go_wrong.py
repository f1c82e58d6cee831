"""What a student meets when things go wrong: interrupts, damaged or hostile files, outputs that already exist,
and retraining in the same process."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from labcore.__main__ import main
from labcore.core.parallel import map_in_workers
from labcore.data.datasets import DatasetError, PreferencePair, load_dataset, save_dataset
from labcore.sim.models import GaussianMLPConfig, load_policy, policy_from_config, save_policy
from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs

REPO = Path(__file__).resolve().parents[1]
ENV = "metaworld/bin-picking-v3"


def children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``, from ``/proc``."""
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                fields = Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                found.append(int(entry))
    return found


def alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _logged_job(args):
    log, x = args
    with open(log, "a") as f:
        f.write(f"{x}\n")
    time.sleep(0.05)
    if x == 13:
        raise ValueError("job 13 failed")
    return x * x


def test_map_in_workers_keeps_the_order(tmp_path):
    log = tmp_path / "log"
    assert map_in_workers(_logged_job, [(log, x) for x in range(12)], 2, progress=False) == [x * x for x in range(12)]


def test_an_error_in_one_job_ends_every_worker_and_the_rest_of_the_work(tmp_path):
    log = tmp_path / "log"
    with pytest.raises(ValueError, match="job 13"):
        map_in_workers(_logged_job, [(log, x) for x in range(400)], 2, progress=False)
    assert children(os.getpid()) == []
    done = len(log.read_text().split())
    time.sleep(0.5)
    assert len(log.read_text().split()) == done < 100  # nothing ran on after the error


HOW = {
    "SIGINT to the process (JupyterLab's interrupt)": lambda p: os.kill(p.pid, signal.SIGINT),
    "SIGINT to the process group (Ctrl-C)": lambda p: os.killpg(p.pid, signal.SIGINT),
    "SIGTERM to the process (kill)": lambda p: os.kill(p.pid, signal.SIGTERM),
}


@pytest.mark.parametrize("how", list(HOW))
def test_an_interrupt_stops_a_parallel_collection_and_writes_nothing(tmp_path, how):
    out = tmp_path / "demos-v0"
    proc = subprocess.Popen(
        [sys.executable, "-m", "labcore", "collect", "--env", ENV, "--policy", "scripted", "--noise", "0.1", "--episodes", "400",
         "--workers", "2", "--out", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
        env=dict(os.environ, LAB_HEADLESS="1", MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl")),
    )
    try:
        deadline = time.monotonic() + 180
        while len(children(proc.pid)) < 2 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
        workers = children(proc.pid)
        assert len(workers) >= 2, "the collection never started its workers"
        time.sleep(3)  # let them get going
        sent = time.monotonic()
        HOW[how](proc)
        _, err = proc.communicate(timeout=60)
        print(f"{how}: stopped {time.monotonic() - sent:.2f} s after the signal")
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "interrupted: stopped collect after" in err and "Traceback" not in err
    assert not out.exists() and list(tmp_path.iterdir()) == []  # neither the dataset nor a temporary folder
    time.sleep(0.5)
    assert [w for w in workers if alive(w)] == []


def test_collect_refuses_an_existing_output_before_any_work(tmp_path, capsys, monkeypatch):
    out = tmp_path / "demos-v0"
    out.mkdir()
    import labcore.sim.rollouts

    monkeypatch.setattr(labcore.sim.rollouts, "run_jobs", lambda *a, **k: pytest.fail("collected although --out exists"))
    assert main(["collect", "--env", ENV, "--policy", "scripted", "--episodes", "3", "--out", str(out)]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["collect", "--env", ENV, "--policy", "scripted", "--episodes", "3", "--out", str(tmp_path / "demos")]) == 2
    assert "demos-v0" in capsys.readouterr().err  # the fix: a versioned name, as Minari ids need


# --- damaged inputs: one error line naming the file, exit status 2, no traceback --------------------------------------

@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    episodes = run_jobs(collection_jobs(ENV, 3, seed=3, max_episode_steps=10), [PolicySpec("scripted", 0.3)], workers=1, progress=False)
    path = tmp_path_factory.mktemp("data") / "good-v0"
    save_dataset(path, episodes, {"env_id": ENV, "policy_ids": [episodes[0].policy_id], "max_episode_steps": 10},
                 pairs=[PreferencePair(0, 0, 5, 1, 0, 5, 1.0)])
    return path


def _truncate(file: Path) -> None:
    file.write_bytes(file.read_bytes()[: file.stat().st_size // 2])


def _corrupt(file: Path) -> None:
    blob = bytearray(file.read_bytes())
    blob[:2048] = bytes(np.random.default_rng(0).integers(0, 256, 2048, dtype=np.uint8))
    file.write_bytes(bytes(blob))


DAMAGE = {
    "truncated HDF5": ("data/main_data.hdf5", _truncate),
    "corrupted HDF5": ("data/main_data.hdf5", _corrupt),
    "malformed collection.json": ("collection.json", lambda f: f.write_text('{"env_id": "metaworld/bin-picking-v3", ')),
    "collection.json not an object": ("collection.json", lambda f: f.write_text("[1, 2]")),
    "pairs.csv with binary garbage": ("pairs.csv", lambda f: f.write_bytes(b"\xff\xfe\x00\x81garbage\n")),
    "pairs.csv with a wrong header": ("pairs.csv", lambda f: f.write_text("a,b\n1,2\n")),
}


def _one_clean_error(capsys, names: str) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1 and err.startswith("error: "), err
    assert names in err, err
    return err


@pytest.mark.parametrize("damage", list(DAMAGE))
def test_a_damaged_dataset_gives_one_clear_error(tmp_path, dataset, capsys, damage):
    path = tmp_path / "copy-v0"
    shutil.copytree(dataset, path)
    name, spoil = DAMAGE[damage]
    spoil(path / name)
    with pytest.raises(DatasetError, match=Path(name).name):
        load_dataset(path)
    assert main(["train-bc", "--data", str(path), "--out", str(tmp_path / "bc.pt"), "--epochs", "1"]) == 2
    _one_clean_error(capsys, Path(name).name)
    assert not (tmp_path / "bc.pt").exists()


def test_a_truncated_dataset_on_the_real_command_line(tmp_path, dataset):
    path = tmp_path / "copy-v0"
    shutil.copytree(dataset, path)
    _truncate(path / "data" / "main_data.hdf5")
    run = subprocess.run([sys.executable, "-m", "labcore", "train-bc", "--data", str(path), "--out", str(tmp_path / "bc.pt")],
                         cwd=REPO, capture_output=True, text=True, timeout=300)
    assert run.returncode == 2 and "Traceback" not in run.stderr and "main_data.hdf5" in run.stderr, run.stderr


def _policy(seed: int):
    torch.manual_seed(seed)
    return policy_from_config(GaussianMLPConfig(obs_dim=39, act_dim=4, hidden=(8,)))


class _Hostile:
    """Unpickling this runs a shell command: what a crafted checkpoint would do."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


CHECKPOINTS = {
    "another program's file": lambda p, tmp: torch.save({"weights": torch.zeros(3)}, p),
    "a newer checkpoint format": lambda p, tmp: torch.save({"format": "labcore.gaussian_mlp/2", "labcore_version": "9.0"}, p),
    "the right tag, damaged contents": lambda p, tmp: torch.save({"format": "labcore.gaussian_mlp/1", "config": {"obs_dim": 3}}, p),
    "a truncated checkpoint": lambda p, tmp: (save_policy(_policy(0), p), _truncate(p)),
    "a pickled callable": lambda p, tmp: torch.save({"format": "labcore.gaussian_mlp/1", "payload": _Hostile(tmp / "pwned")}, p),
}


@pytest.mark.parametrize("kind", list(CHECKPOINTS))
def test_a_bad_checkpoint_is_refused_with_one_clear_error_and_never_run(tmp_path, capsys, kind):
    path = tmp_path / "policy.pt"
    CHECKPOINTS[kind](path, tmp_path)
    with pytest.raises(ValueError, match="policy.pt"):
        load_policy(path)
    assert main(["evaluate", "--env", ENV, "--policy", str(path), "--seeds", "1", "--goals", "1", "--workers", "1",
                 "--out", str(tmp_path / "eval.json")]) == 2
    _one_clean_error(capsys, "policy.pt")
    assert not (tmp_path / "pwned").exists()  # the pickled command never ran
    assert not (tmp_path / "eval.json").exists()


def test_a_damaged_calibration_file_names_itself(tmp_path, monkeypatch):
    import labcore.studies.policy_label as study

    (tmp_path / "mixture_calibration_bin-picking-v3.json").write_text("{oops")
    monkeypatch.setattr(study, "RESULTS_DIR", tmp_path)
    with pytest.raises(ValueError, match="mixture_calibration_bin-picking-v3.json: not valid JSON"):
        study.behaviour_levels("bin-picking-v3")


def test_a_missing_calibration_names_the_command_that_makes_it(tmp_path, monkeypatch):
    import labcore.studies.policy_label as study

    monkeypatch.setattr(study, "RESULTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match=r"python -m labcore calibrate --family mixture --env metaworld/bin-picking-v3"):
        study.behaviour_levels("bin-picking-v3")


# --- retraining in one process gives the same numbers --------------------------------------------------------------

def test_a_checkpoint_retrained_to_the_same_path_is_not_served_from_a_stale_cache(tmp_path):
    """Evaluating, retraining to the same file and evaluating again in one process used the first policy again."""
    path = tmp_path / "policy.pt"
    jobs = collection_jobs(ENV, 2, seed=0, max_episode_steps=5, deterministic=True)
    means = []
    for seed in (0, 1):
        save_policy(_policy(seed), path)
        episodes = run_jobs(jobs, [PolicySpec("checkpoint", None, str(path))], workers=1, progress=False)
        expected = load_policy(path).action_distribution(episodes[0].observations[0])[0]
        np.testing.assert_allclose(episodes[0].action_mean[0], expected, rtol=1e-6)
        means.append(episodes[0].action_mean[0])
    assert not np.allclose(means[0], means[1])


_BC_IN_A_FRESH_PROCESS = """
import hashlib, sys
from labcore.learn.bc import BCConfig, train_bc
from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs
eps = run_jobs(collection_jobs("dmc/point_mass-easy", 4, seed=0, max_episode_steps=30), [PolicySpec("scripted", 0.1)], workers=1, progress=False)
policy, _ = train_bc(eps, BCConfig(epochs=3, batch_size=32, successful_only=False, seed=5), progress=False)
print(hashlib.sha256(b"".join(t.detach().numpy().tobytes() for t in policy.state_dict().values())).hexdigest())
"""


def test_bc_gives_the_same_bits_in_this_process_and_in_a_fresh_one():
    # one process with torch's default threads (one per core), one with a single thread, and this one
    default_threads = {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}
    here = subprocess.run([sys.executable, "-c", _BC_IN_A_FRESH_PROCESS], cwd=REPO, capture_output=True, text=True, timeout=300,
                          env=default_threads)
    again = subprocess.run([sys.executable, "-c", _BC_IN_A_FRESH_PROCESS], cwd=REPO, capture_output=True, text=True, timeout=300,
                           env=dict(os.environ, OMP_NUM_THREADS="1"))
    namespace: dict = {}
    import contextlib
    import io

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        exec(_BC_IN_A_FRESH_PROCESS, namespace)
    assert here.returncode == 0, here.stderr
    assert here.stdout.split()[-1] == again.stdout.split()[-1] == buffer.getvalue().split()[-1]
