"""The Meshcat page as a student sees it: opened in a real browser (headless Chromium from Debian's package, driven by
Playwright), offline. ``make test`` installs Chromium when it is missing."""

import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
from sockets import listening, loopback, processes

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
# software WebGL (SwiftShader) and no background traffic: the probe of this machine needs all of these
CHROMIUM_ARGS = ["--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic"]


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).is_file():
        pytest.fail("Chromium is not installed: `make test` installs Debian's package (apt-get install chromium).")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        yield browser
        browser.close()


def _pixels(png: bytes) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(io.BytesIO(png), format="png")[..., :3]  # [H, W, 3] in 0..1


def test_the_meshcat_page_draws_the_robot_plays_and_stays_offline(tmp_path, browser):
    from labcore.sim.replay import record_rollouts
    from labcore.sim.rollouts import PolicySpec

    page_file = tmp_path / "rollout.html"
    record_rollouts("metaworld/bin-picking-v3", PolicySpec("scripted", 0.0), 1, tmp_path / "rollout.rrd", page_file,
                    max_episode_steps=150, progress=False)
    page = browser.new_page(viewport={"width": 900, "height": 600})
    requests, problems = [], []
    page.on("request", lambda r: requests.append(r.url))
    page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    started = time.monotonic()
    page.goto(page_file.as_uri())
    page.wait_for_selector("canvas", timeout=30_000)
    time.sleep(0.5)
    first = _pixels(page.screenshot())
    time.sleep(1.0)
    later = _pixels(page.screenshot())
    page.close()

    assert problems == []
    assert [u for u in requests if not u.startswith(("file://", "data:", "blob:"))] == []
    # the Sawyer arm is red: it fills a visible share of the view (Meshcat's default camera left it at a few pixels)
    red = (first[..., 0] > 0.3) & (first[..., 1] < 0.2) & (first[..., 2] < 0.2)
    moved = (np.abs(later - first).max(axis=-1) > 0.1).mean()
    print(f"Meshcat page: opened and checked in {time.monotonic() - started:.1f} s; the arm fills {red.mean():.1%} of the view, "
          f"{moved:.1%} of the pixels changed in one second")
    assert red.mean() > 0.015, f"only {red.mean():.2%} of the view shows the arm"
    assert moved > 0.002, "the animation does not play on open"


LIVE_NOTEBOOK_CELLS = [
    "from labcore.viz.notebook import live_viewer\nviewer = live_viewer(height=420)\nprint('live viewer:', viewer is not None)",
    # a real trainer on small real data; the callback's pause stands in for the seconds an epoch of a real task takes.
    # A student starts training whenever they like: here once the test has seen the viewer drawn (it writes `go`)
    """import time
from pathlib import Path
while not Path("go").exists():
    time.sleep(0.2)
import numpy as np, torch
from labcore.data.labels import report_rule_pairs
from labcore.learn.pair_training import EpisodeTensors, PairIndex, PreferenceConfig, train_preferences
from labcore.sim.models import GaussianMLPConfig, GaussianMLPPolicy
from labcore.sim.rollouts import PolicySpec, collection_jobs, run_jobs
from labcore.viz.rerun_metrics import RerunMetricsLogger
episodes = run_jobs(collection_jobs("dmc/point_mass-easy", 12, seed=0, max_episode_steps=30, policy_indices=[i % 2 for i in range(12)]),
                    [PolicySpec("scripted", 0.1), PolicySpec("scripted", 0.8)], workers=1, progress=False)
for i, e in enumerate(episodes):
    e.episode_id = i
    e.success[:] = e.job.policy_index == 0
pairs = report_rule_pairs(episodes, 4, np.random.default_rng(0))
data = EpisodeTensors.from_episodes(episodes)
torch.manual_seed(0)
reference = GaussianMLPPolicy(GaussianMLPConfig(obs_dim=4, act_dim=2, hidden=(32, 32)))
EPOCHS = 24
logger = RerunMetricsLogger("curves.rrd", recording_name="dpo-live", last_epoch=EPOCHS, live=viewer)
def paced(epoch, metrics):
    print(f"epoch {epoch}", flush=True)
    time.sleep(1.0)
train_preferences(reference, data, PairIndex.from_pairs(pairs, episodes, data.obs.shape[1]),
                  PreferenceConfig(method="dpo", epochs=EPOCHS, batch_size=8, lr=3e-3), on_epoch=[logger, paced], progress=False)
logger.close()
print("training done")""",
    """from labcore.sim.replay import record_rollouts
record_rollouts("metaworld/bin-picking-v3", PolicySpec("scripted", 0.0), 1, "scene.rrd", max_episode_steps=80, progress=False, live=viewer)
print("rollout done")""",
]


@pytest.fixture(scope="module")
def jupyterlab(tmp_path_factory):
    """A JupyterLab server as `make lab` starts it (its config file; not headless: kernels show viewers) on a free port."""
    import json
    import os
    import secrets
    import socket
    import subprocess
    import sys

    root = tmp_path_factory.mktemp("lab")
    cells = [{"cell_type": "code", "metadata": {}, "source": c, "outputs": [], "execution_count": None} for c in LIVE_NOTEBOOK_CELLS]
    notebook = {"cells": cells, "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3", "language": "python"}},
                "nbformat": 4, "nbformat_minor": 5}
    (root / "live.ipynb").write_text(json.dumps(notebook))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    token = secrets.token_hex(16)
    env = {k: v for k, v in os.environ.items() if k != "LAB_HEADLESS"}
    log = open(root / "server.log", "w")
    config = Path(__file__).resolve().parents[1] / "jupyter_server_config.json"
    server = subprocess.Popen([sys.executable, "-m", "jupyter", "lab", "--no-browser", "--ServerApp.ip=127.0.0.1", f"--ServerApp.port={port}",
                               f"--IdentityProvider.token={token}", f"--ServerApp.root_dir={root}", f"--config={config}",
                               "--LabApp.expose_app_in_browser=True", "--allow-root"],
                              env=env, cwd=root, stdout=log, stderr=subprocess.STDOUT)
    try:
        yield f"http://127.0.0.1:{port}", token, root, server.pid
    finally:
        server.terminate()  # the server shuts its kernels down
        try:
            server.wait(20)
        except subprocess.TimeoutExpired:
            server.kill()
        log.close()


def _kernels_of(server_pid: int) -> list[int]:
    """The process ids of the kernels a Jupyter server started (its children running ipykernel)."""
    return [pid for pid, (parent, cmdline) in processes().items() if parent == server_pid and "ipykernel" in cmdline]


def _coloured(pixels: np.ndarray) -> np.ndarray:
    """Strongly coloured pixels, ``[H, W]``: Rerun draws series in saturated colours on grey panels."""
    return pixels.max(axis=-1) - pixels.min(axis=-1) > 0.25


KERNEL_CONNECTED = ("() => { const w = window.jupyterapp && window.jupyterapp.shell.currentWidget; const k = w && w.sessionContext && "
                    "w.sessionContext.session && w.sessionContext.session.kernel; return !!k && k.connectionStatus === 'connected'; }")


def test_a_training_cell_streams_its_curves_and_a_rollout_its_scene_into_the_inline_rerun_viewer(browser, jupyterlab):
    """``LAB_BROWSER_SHOTS=DIR`` keeps the screenshots the test looked at; ``LAB_BROWSER_CONSOLE=1`` prints the page's console."""
    import os

    import matplotlib.image

    base, token, root, server_pid = jupyterlab
    page = browser.new_page(viewport={"width": 1200, "height": 1000})
    page.set_default_timeout(60_000)
    requests, refused, problems = [], [], []
    page.on("request", lambda r: requests.append(r.url))
    page.on("requestfailed", lambda r: refused.append(r.url) if "ERR_BLOCKED_BY_CSP" in (r.failure or "") else None)
    page.on("pageerror", lambda e: problems.append(str(e)))
    page.on("console", lambda m: print(f"[console {m.type}] {m.text[:300]}", flush=True) if os.environ.get("LAB_BROWSER_CONSOLE") else None)
    started = time.monotonic()
    for _ in range(120):  # the server takes a few seconds to listen
        try:
            page.goto(f"{base}/lab/tree/live.ipynb?token={token}")
            break
        except Exception:
            time.sleep(0.5)
    page.wait_for_function(KERNEL_CONNECTED, timeout=90_000)
    # not awaited: the command's promise settles only when every cell has run
    page.evaluate("() => { window.jupyterapp.commands.execute('notebook:run-all-cells'); }")
    print(f"[browser test] JupyterLab open after {time.monotonic() - started:.0f} s", flush=True)
    page.wait_for_selector(".rerun_notebook canvas", timeout=180_000)
    print(f"[browser test] viewer canvas after {time.monotonic() - started:.0f} s", flush=True)
    canvas = page.locator(".rerun_notebook canvas").first
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline and _pixels(canvas.screenshot()).std() < 0.02:  # until the viewer has drawn its panels
        time.sleep(1.0)
    loaded = time.monotonic() - started
    before = _coloured(_pixels(canvas.screenshot()))  # the viewer's own colours, before any curve
    (root / "go").write_text("")  # the training cell starts now, so the test sees the curves grow from the first epoch

    def outputs() -> str:
        """What the cells printed (their outputs, not their sources)."""
        return page.eval_on_selector_all(".jp-OutputArea-output", "els => els.map(e => e.innerText).join('\\n')")

    def epoch_shown() -> tuple[int, str]:
        text = outputs()
        return max([int(line.split()[1]) for line in text.splitlines() if line.startswith("epoch ")] or [-1]), text

    curves: list[tuple[int, float]] = []
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        epoch, text = epoch_shown()
        shot = _pixels(canvas.screenshot())
        new = (_coloured(shot) & ~before)[int(0.12 * shot.shape[0]):int(0.75 * shot.shape[0])]  # plot areas, legends left out
        curves.append((epoch, float(new.any(axis=0).mean())))  # share of x positions the curves have reached
        if os.environ.get("LAB_BROWSER_SHOTS"):
            matplotlib.image.imsave(Path(os.environ["LAB_BROWSER_SHOTS"]) / f"curves_{len(curves):02d}_epoch{epoch}.png", shot)
        if "training done" in text:
            break
        time.sleep(0.3)
    deadline = time.monotonic() + 120
    while "rollout done" not in outputs() and time.monotonic() < deadline:
        time.sleep(0.5)
    time.sleep(2.0)
    scene = _pixels(canvas.screenshot())
    if os.environ.get("LAB_BROWSER_SHOTS"):
        matplotlib.image.imsave(Path(os.environ["LAB_BROWSER_SHOTS"]) / "scene.png", scene)
    text = outputs()
    shown = page.inner_text("body")  # everything on screen, notifications included
    kernels = _kernels_of(server_pid)
    kernel_sockets = {pid: listening(pid) for pid in kernels}  # while the kernel still holds its viewer and recordings
    page.close()

    assert "live viewer: True" in text and "Timed out" not in text and "Traceback" not in text, text[:3000]
    assert problems == []
    # the kernel that streamed listens on nothing but loopback (its own Jupyter channels; the viewer needs no port)
    assert kernels and all(loopback(a) for sockets in kernel_sockets.values() for a in sockets), kernel_sockets
    # the page asked nothing of any host but the Jupyter server: the stream came through the widget's channel, and
    # neither the viewer nor JupyterLab phoned home (telemetry, version checks, news)
    outside = [u for u in requests if not u.startswith((base, "data:", "blob:"))]
    assert outside == [], outside
    # and it did not ask the student about Jupyter's news (`make install` switches that prompt off)
    assert "Jupyter news" not in shown, "JupyterLab asked about its news: run `make install` (it disables the announcements plugin)"
    during = [(e, c) for e, c in curves if 0 <= e < 24]
    print(f"JupyterLab: viewer on screen after {loaded:.0f} s; share of the plots' width the curves reach, by epoch {[(e, round(c, 4)) for e, c in during]}; "
          f"whole test {time.monotonic() - started:.0f} s")
    assert len(during) >= 3, f"too few looks while training ran: {curves}"
    early, late = during[0], during[-1]
    # the curves reach further in proportion to the epochs logged; on a slow machine the first look may come only after
    # several epochs, when no doubling is left to see, so the growth asked for is capped by what the epochs allow
    growth = min(2.0, 0.6 * (late[0] + 1) / (early[0] + 1))
    assert late[0] >= early[0] + 10 and late[1] > growth * early[1] > 0, f"the curves did not grow while the cell ran: {during}"
    red = (scene[..., 0] > 0.3) & (scene[..., 1] < 0.2) & (scene[..., 2] < 0.2)
    print(f"the streamed scene: the Sawyer arm fills {red.mean():.1%} of the viewer")
    assert red.mean() > 0.01, "the rollout's scene did not draw (no arm in view)"


PANEL_CELLS = [
    """import numpy as np
from labcore.data.labels import SegmentPairs
from labcore.online.teacher_panel import TeacherPanel
from labcore.sim.envs import EnvSpec, make_env_from_spec
from labcore.sim.policies import scripted_policy
from labcore.sim.replay import rollout_with_poses
from labcore.sim.rollouts import EpisodeJob

env_id = "metaworld/bin-picking-v3"
episodes = []
for i in range(3):
    spec = EnvSpec(env_id, goal=i, benchmark_seed=1000, max_episode_steps=20)
    episode = rollout_with_poses(make_env_from_spec(spec), scripted_policy(env_id, 0.3), EpisodeJob(spec, seed=i)).episode
    episode.episode_id = i
    episodes.append(episode)
pairs = SegmentPairs(episode=np.array([[0, 1], [1, 2], [2, 0]]), start=np.array([[0, 5], [3, 3], [10, 0]]), length=8,
                     rewards=np.zeros((3, 2, 8)))
panel = TeacherPanel(episodes, pairs, "labels.json", env_id)
display(panel.widget)""",
]


def test_a_student_answers_the_panel_in_jupyterlab_and_every_click_is_saved(browser, jupyterlab):
    """What a student sees: the panel's two segments in the inline Rerun viewer and its four buttons; clicking them in
    the browser writes each answer to the labels file at once."""
    import json

    base, token, root, server_pid = jupyterlab
    cells = [{"cell_type": "code", "metadata": {}, "source": c, "outputs": [], "execution_count": None} for c in PANEL_CELLS]
    (root / "panel.ipynb").write_text(json.dumps({"cells": cells, "metadata": {"kernelspec": {"name": "python3", "display_name": "Python 3",
                                                                                               "language": "python"}}, "nbformat": 4, "nbformat_minor": 5}))
    page = browser.new_page(viewport={"width": 1200, "height": 1000})
    page.set_default_timeout(60_000)
    problems = []
    page.on("pageerror", lambda e: problems.append(str(e)))
    for _ in range(120):
        try:
            # a workspace of its own, reset: the server's default workspace still has the other test's notebook open
            page.goto(f"{base}/lab/workspaces/panel-test/tree/panel.ipynb?token={token}&reset")
            break
        except Exception:
            time.sleep(0.5)
    page.wait_for_function("() => { const w = window.jupyterapp && window.jupyterapp.shell.currentWidget; "
                           "return !!w && !!w.context && w.context.path === 'panel.ipynb'; }", timeout=90_000)
    page.wait_for_function(KERNEL_CONNECTED, timeout=90_000)
    page.evaluate("() => { window.jupyterapp.commands.execute('notebook:run-all-cells'); }")
    left = page.get_by_role("button", name="left is better")
    try:
        left.wait_for(timeout=180_000)
    except Exception:
        shown = page.eval_on_selector_all(".jp-OutputArea-output", "els => els.map(e => e.innerText).join('\\n')")
        raise AssertionError(f"no panel buttons; the cell shows: {shown[:3000]!r}; page errors: {problems}") from None
    page.get_by_text("Query 1 of 3").wait_for(timeout=60_000)
    page.wait_for_selector(".rerun_notebook canvas", timeout=180_000)  # the two segments' viewer
    labels = root / "labels.json"

    def answers_after(click) -> list:
        click()
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            answers = json.loads(labels.read_text())["answers"] if labels.exists() else []
            if answers and sum(a is not None for a in answers) == expected[0]:
                return answers
            time.sleep(0.2)
        return json.loads(labels.read_text())["answers"]

    expected = [1]
    assert answers_after(left.click) == ["a", None, None]
    page.get_by_text("Query 2 of 3").wait_for(timeout=60_000)
    expected = [2]
    assert answers_after(page.get_by_role("button", name="equally good").click) == ["a", "equal", None]
    expected = [3]
    page.get_by_text("Query 3 of 3").wait_for(timeout=60_000)
    assert answers_after(page.get_by_role("button", name="right is better").click) == ["a", "equal", "b"]
    page.get_by_text("All 3 queries answered").wait_for(timeout=60_000)
    page.close()
    assert problems == []
