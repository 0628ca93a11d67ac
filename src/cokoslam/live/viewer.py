"""Starting or finding the Rerun viewer a run streams to (live.viewer = spawn or web).

The viewer is a process of its own (`python -m rerun_cli`, shipped in the rerun-sdk wheel), started
once, detached, so that it stays open after the run: `coko run` / `coko demo` start it before the
server and the agents, `coko server` when none is running yet. Every process then streams to its
gRPC port; an agent only connects when a viewer is already there (it never starts one).
"""

from __future__ import annotations

import logging
import socket
import subprocess
import sys
import time
from urllib.parse import quote

from cokoslam.live.recorder import LiveSettings, require_rerun

log = logging.getLogger(__name__)

START_TIMEOUT_S = 30.0


def viewer_url(port: int) -> str:
    """The gRPC address the SDK streams to (Rerun's form, on this machine)."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def viewer_is_up(port: int, timeout_s: float = 0.2) -> bool:
    """True when something accepts connections on the viewer's port on this machine."""
    try:
        with socket.create_connection(("127.0.0.1", port), timeout=timeout_s):
            return True
    except OSError:
        return False


def ensure_viewer(settings: LiveSettings) -> str | None:
    """The viewer's gRPC URL, after starting the viewer if none is up; None when live.viewer is none
    or it did not start (then a warning says so, and the run logs to its files only)."""
    if settings.viewer == "none":
        return None
    url = viewer_url(settings.port)
    if viewer_is_up(settings.port):
        return url
    require_rerun()
    args = [sys.executable, "-m", "rerun_cli", "--port", str(settings.port)]
    if settings.viewer == "web":
        args += ["--serve-web", "--web-viewer-port", str(settings.web_port)]
    proc = subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.monotonic() + START_TIMEOUT_S
    while not viewer_is_up(settings.port):
        if proc.poll() is not None or time.monotonic() > deadline:
            hint = " (no display? live.viewer=web serves it to a browser instead)" if settings.viewer == "spawn" else ""
            log.warning("live view: the Rerun viewer (%s) did not start%s; the run logs to its .rrd files only", " ".join(args[1:]), hint)
            return None
        time.sleep(0.2)
    if settings.viewer == "web":
        log.info("live view: open http://127.0.0.1:%d/?url=%s", settings.web_port, quote(url, safe=""))
    else:
        log.info("live view: Rerun viewer listening on %s", url)
    return url
