"""The Meshcat page as a student sees it: opened in a real browser (headless Chromium from Debian's package, driven by
Playwright), offline. ``make test`` installs Chromium when it is missing."""

import io
import shutil
import time
from pathlib import Path

import numpy as np
import pytest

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
    from labcore.replay import record_rollouts
    from labcore.rollouts import PolicySpec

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
