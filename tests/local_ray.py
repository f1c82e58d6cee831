"""A real two-node Ray cluster on loopback addresses for the tests, stopped by process id.

The head runs on 127.0.0.2 and the second node on 127.0.0.3: Ray silently
replaces 127.0.0.1 by the machine's external address. ``ray stop`` would kill
every Ray process of the machine by name, so the cluster is stopped by its own
process ids: those whose command line names this cluster's temporary folder,
and their descendants (workers and agents rename themselves), raylets first,
then the rest, then the GCS server.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from labcore.sweep.runner import RAY_ENV
from sockets import processes as _processes

OBJECT_STORE_BYTES = 100_000_000  # Ray reserves 7.5 GB per node by default


def _free_port(host: str) -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class LocalRayCluster:
    def __init__(self):
        self.temp = Path(tempfile.mkdtemp(prefix="ray", dir="/tmp"))  # short: Ray's socket paths are limited to ~107 characters
        self.port = _free_port("127.0.0.2")
        self.address = f"127.0.0.2:{self.port}"
        self.env = dict(os.environ, **RAY_ENV)
        ray = str(Path(sys.executable).with_name("ray"))
        common = ["--num-cpus=1", f"--object-store-memory={OBJECT_STORE_BYTES}", "--disable-usage-stats", f"--temp-dir={self.temp}"]
        subprocess.run([ray, "start", "--head", "--node-ip-address=127.0.0.2", f"--port={self.port}", "--include-dashboard=false", *common],
                       env=self.env, check=True, capture_output=True, timeout=120)
        subprocess.run([ray, "start", f"--address={self.address}", "--node-ip-address=127.0.0.3", *common],
                       env=self.env, check=True, capture_output=True, timeout=120)

    def own_processes(self) -> dict[int, str]:
        """This cluster's processes (pid -> command line): those naming its folder, and their descendants."""
        table = _processes()
        mine = {pid for pid, (_, cmd) in table.items() if str(self.temp) in cmd and pid != os.getpid()}
        grew = True
        while grew:
            grew = False
            for pid, (ppid, _) in table.items():
                if ppid in mine and pid not in mine and pid != os.getpid():
                    mine.add(pid)
                    grew = True
        return {pid: table[pid][1] for pid in mine}

    def worker_pids(self) -> list[int]:
        return [pid for pid, cmd in self.own_processes().items() if "default_worker.py" in cmd or cmd.startswith("ray::")]

    def stop(self) -> list[int]:
        """Stop every process of this cluster by pid; returns those still alive afterwards (should be none)."""
        procs = self.own_processes()
        order = ([p for p, c in procs.items() if "raylet/raylet" in c]
                 + [p for p, c in procs.items() if "raylet/raylet" not in c and "gcs_server" not in c]
                 + [p for p, c in procs.items() if "gcs_server" in c])
        for pid in order:
            try:
                os.kill(pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
        deadline = time.monotonic() + 3  # nothing in a test cluster needs a graceful exit; 15 s here cost the suite 15.8 s of teardown
        while time.monotonic() < deadline and any(_alive(p) for p in order):
            time.sleep(0.2)
        for pid in order:
            if _alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        time.sleep(0.5)
        return [p for p in order if _alive(p)]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rindex(")") + 2] != "Z"
