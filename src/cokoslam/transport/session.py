"""Zenoh sessions of the Coko transport (DESIGN §2, §6): the server's router, the agents' clients.

The server opens a Zenoh *router* that LISTENS on one endpoint (default `tcp/127.0.0.1:7447`); each
agent opens a Zenoh *client* that CONNECTS to it. A client talks only to its router, which is
exactly the star we want (agents never talk to each other), and a client reconnects by itself when
the router comes back after a restart. Multicast scouting is off on both sides: the endpoint is
given, nothing is discovered on the network. A user's Zenoh config file (`zenoh_config=`,
`coko server|agent --zenoh-config`) brings TLS, mTLS, authentication and access control; it is
merged under ours (`_Config`).
"""

from __future__ import annotations

import json
import logging
import re
from pathlib import Path

import zenoh

from cokoslam.errors import TransportError
from cokoslam.transport import DEFAULT_ENDPOINT

log = logging.getLogger(__name__)

_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9-]*/\S+$")


def _check_endpoint(endpoint: str) -> None:
    if not isinstance(endpoint, str) or not _ENDPOINT_RE.match(endpoint):
        raise TransportError(f"endpoint {endpoint!r} is not a Zenoh locator like tcp/127.0.0.1:7447")


class _Config:
    """The Zenoh config we build, on top of an optional user file (JSON5/JSON/YAML, Zenoh's own
    schema: TLS, authentication, access control, ...). `set` writes one of our settings unless the
    file set that key itself (its value differs from Zenoh's default): the file wins, so a user can
    change our endpoints, retry or size limits; only `mode` is fixed by our topology."""

    def __init__(self, mode: str, user_file: Path | str | None) -> None:
        self.user_file = None if user_file is None else Path(user_file)
        if self.user_file is None:
            self.config = zenoh.Config()
        else:
            if not self.user_file.is_file():
                raise TransportError(f"{self.user_file}: Zenoh config file not found")
            try:
                self.config = zenoh.Config.from_file(str(self.user_file))
            except zenoh.ZError as exc:
                raise TransportError(f"{self.user_file}: not a valid Zenoh config ({short_error(exc)})") from None
        self._defaults = zenoh.Config()
        user_mode = json.loads(self.config.get_json("mode"))  # get_json returns JSON text
        if self.user_file is not None and user_mode not in (None, mode):
            raise TransportError(f"{self.user_file}: sets mode {user_mode}, but this end of a Coko link must be a {mode}")
        self.config.insert_json5("mode", json.dumps(mode))

    def set(self, key: str, value_json5: str) -> None:
        if self.user_file is not None and self.config.get_json(key) != self._defaults.get_json(key):
            log.info("zenoh: %s from %s", key, self.user_file)
            return
        self.config.insert_json5(key, value_json5)


def _base_config(mode: str, user_file: Path | str | None = None) -> _Config:
    config = _Config(mode, user_file)
    config.set("scouting/multicast/enabled", "false")  # the endpoint is given; discover nothing
    return config


def open_client(endpoint: str, connect_timeout_s: float, zenoh_config: Path | str | None = None) -> zenoh.Session:
    """A client session connected to the server's router, or TransportError after `connect_timeout_s`."""
    _check_endpoint(endpoint)
    config = _base_config("client", zenoh_config)
    config.set("connect/endpoints", json.dumps([endpoint]))
    config.set("connect/timeout_ms", str(max(1, int(connect_timeout_s * 1000))))
    config.set("connect/exit_on_failure", "true")
    # Retry often: an agent may start before the server, and must come back quickly after a server restart.
    config.set("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}))
    try:
        return zenoh.open(config.config)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot reach the Coko server at {endpoint} within {connect_timeout_s:g} s ({short_error(exc)})") from None


def open_router(listen: str, max_message_bytes: int, zenoh_config: Path | str | None = None) -> zenoh.Session:
    """A router session listening on `listen`, or TransportError if the endpoint cannot be bound."""
    _check_endpoint(listen)
    config = _base_config("router", zenoh_config)
    config.set("listen/endpoints", json.dumps([listen]))
    config.set("listen/exit_on_failure", "true")
    config.set("scouting/delay", "0")  # a router otherwise waits 500 ms in open() for scouting we do not do
    # Refuse oversized messages in Zenoh itself, before they are reassembled in memory (64 KiB slack for framing).
    config.set("transport/link/rx/max_message_size", str(int(max_message_bytes) + 65536))
    try:
        return zenoh.open(config.config)
    except zenoh.ZError as exc:
        raise TransportError(f"cannot listen on {listen} ({short_error(exc)})") from None


def short_error(exc: Exception) -> str:
    """Zenoh errors carry Rust source locations; keep the first clause on one line."""
    text = " ".join(str(exc).split())
    return text.split(" at /")[0][:200]
