"""Meshcat's own server, listening on the loopback address only.

meshcat 0.3.2 starts its server (``python -m meshcat.servers.zmqserver``) with
its ZMQ socket on 127.0.0.1 but its web page on every interface: tornado's
``Application.listen(port)`` is called without an address, so while a kernel
runs, any host on the network could open the scene. :func:`start_server` runs
the same server in a process of its own with ``listen`` bound to 127.0.0.1
(meshcat has no option for it), and ``python -m labcore.viz.meshcat_loopback``
is that process.
"""

from __future__ import annotations

import re
import subprocess
import sys

LOOPBACK = "127.0.0.1"


def start_server(timeout_s: float = 60.0) -> tuple[subprocess.Popen, str, str]:
    """Start the server; returns ``(process, zmq_url, web_url)`` (stop it with ``process.kill()``)."""
    import tempfile
    import threading

    errors = tempfile.TemporaryFile()  # not a pipe: a long-lived server's log must never fill it and block
    proc = subprocess.Popen([sys.executable, "-u", "-m", __name__], stdout=subprocess.PIPE, stderr=errors,
                            start_new_session=True)  # a cell interrupted in Jupyter must not take the server down mid-export
    watchdog = threading.Timer(timeout_s, proc.kill)  # a server that never says where it listens is stopped
    watchdog.start()
    found: dict[str, str] = {}
    try:
        while len(found) < 2:
            line = proc.stdout.readline().decode(errors="replace").strip()
            match = re.match(r"^(zmq_url|web_url)=(.*)$", line)
            if match:
                found[match.group(1)] = match.group(2)
            elif not line and proc.poll() is not None:
                errors.seek(0)
                err = errors.read().decode(errors="replace")[-2000:]
                raise RuntimeError(f"the Meshcat server did not start (exit {proc.poll()}): {err}")
    finally:
        watchdog.cancel()
    return proc, found["zmq_url"], found["web_url"]


def main() -> None:
    import tornado.web

    listen = tornado.web.Application.listen

    def on_loopback(self, port, address=LOOPBACK, **kwargs):
        return listen(self, port, address=LOOPBACK, **kwargs)

    tornado.web.Application.listen = on_loopback
    from meshcat.servers.zmqserver import main as meshcat_main

    sys.argv = [sys.argv[0]]  # meshcat's defaults: its ZMQ socket is on 127.0.0.1 already
    meshcat_main()


if __name__ == "__main__":
    main()
