import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LAB_HEADLESS", "1")  # notebooks under nbval show static previews, not viewers
if os.environ.get("PYTEST_XDIST_WORKER"):
    # `make test` runs one worker per core: torch's and BLAS's threads in a worker (and in the kernels, graders and
    # subprocesses it starts, which inherit this) would only wait on the other worker's core, which can make a small
    # training loop ten times slower. Set before anything imports torch; tests that need more threads set them.
    os.environ.setdefault("OMP_NUM_THREADS", "1")

#: Files whose tests ``make test`` (``pytest -n auto``) hands out one by one to the pytest-xdist workers; every
#: other file runs whole on one worker, because its tests share a module fixture (a JupyterLab server, a Ray
#: cluster, a trained policy) or, for a notebook, one kernel that runs the cells in order.
SPLIT_FILES = {"test_grading_robustness.py"}

#: Files that run one after the other on the same worker: lesson 06 replays the policies lesson 03 saved (in the
#: checkout's runs/), and makes its own first when they are not there yet; after 03 on its worker it always finds them.
TOGETHER = {"03_dpo_collapse.ipynb": "03+06", "06_replay_in_rerun_and_meshcat.ipynb": "03+06"}

#: The longest files first (tens of seconds to minutes each on 2 cores, see ``--durations``), so that no worker is
#: left alone with one of them at the end; the rest keep pytest's order.
LONGEST_FIRST = ("test_grading_robustness.py", "test_sweep.py", "05_robosuite_lift.ipynb",
                 "07_online_preferences.ipynb", "test_assignments.py", "04_ppl_vs_cpl.ipynb", "test_policy_label_study.py",
                 "test_envs.py", "test_lift_study.py", "test_training.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a file's tests keep their order


def pytest_xdist_make_scheduler(config, log):
    # xdist's own --dist loadgroup cannot be used: it renames node ids through an attribute pytest 9 no longer reads
    from xdist.scheduler import LoadScopeScheduling

    class ByFile(LoadScopeScheduling):
        def _split_scope(self, nodeid: str) -> str:
            file = nodeid.split("::", 1)[0]
            name = Path(file).name
            return nodeid if name in SPLIT_FILES else TOGETHER.get(name, file)

    config.option.loadscopereorder = False  # keep LONGEST_FIRST: xdist would put the files with most tests first
    return ByFile(config, log)
