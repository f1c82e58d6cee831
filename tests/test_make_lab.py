"""`make lab` as a student meets it: JupyterLab starts (as root too) rooted at the checkout, so runs/ and assets/ are browsable."""

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_make_lab_serves_the_whole_checkout(tmp_path):
    venv = Path(sys.prefix)
    dry = subprocess.run(["make", "-s", "-n", "lab", f"VENV={venv}"], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert dry.returncode == 0, dry.stderr
    command = [line for line in dry.stdout.splitlines() if " lab " in line and "jupyter" in line][-1].split()
    if os.geteuid() == 0:
        assert "--allow-root" in command
    (REPO / "runs").mkdir(exist_ok=True)
    port = _free_port()
    server = subprocess.Popen(command + ["--no-browser", f"--ServerApp.port={port}", "--IdentityProvider.token=lab-test",
                                         "--ServerApp.open_browser=False"],
                              cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True,
                              env=dict(os.environ, JUPYTER_CONFIG_DIR=str(tmp_path / "config"), JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime")))
    try:
        listing = None
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and server.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/contents?token=lab-test", timeout=2) as reply:
                    listing = json.load(reply)
                break
            except OSError:
                time.sleep(0.5)
        assert listing is not None, server.stdout.read().decode() if server.poll() is not None else "JupyterLab did not answer"
        names = {item["name"] for item in listing["content"]}
        assert {"notebooks", "runs", "assets", "labcore", "README.md"} <= names
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
