"""Agent and server ends of the Zenoh transport (DESIGN §2, §6).

Topology: the server opens a Zenoh *router* that LISTENS on one endpoint (default
`tcp/127.0.0.1:7447`); each agent opens a Zenoh *client* that CONNECTS to it. A client talks only
to its router, which is exactly the star we want (agents never talk to each other), and a client
reconnects by itself when the router comes back after a restart. Multicast scouting is off on both
sides: the endpoint is given, nothing is discovered on the network.

Key expressions (one function builds them all, `key_expr`):

    agent -> server   coko/<run>/agent/<i>/submap/<k>   coko/<run>/agent/<i>/done   coko/<run>/agent/<i>/heartbeat
    server -> agent   coko/<run>/agent/<i>/ack           coko/<run>/agent/<i>/poses

Delivery is at-least-once: `AgentLink` keeps every submap and its done message in an outbox until
an ack with the same (agent, submap, content hash) comes back, and a background thread resends
what is unacked after `ack_timeout_s`. An ack for a done message carries submap_id = -1 and the
done message's content hash. The server deduplicates (see `cokoslam.server.store`).

Security (docs/deployment.md): with an HMAC secret every message is signed and every received one
verified (`wire`); with a user's Zenoh config file (`zenoh_config=`, `coko server|agent
--zenoh-config`) TLS, mTLS, authentication and the router's access control come from Zenoh itself.

Threads: Zenoh calls subscriber callbacks on its own threads. Both links keep those callbacks
tiny: the agent's only decode an ack or a pose correction and update a dict or a queue; the
server's only enqueue raw bytes, which the server's main loop takes with `ServerLink.next_message` /
`ServerLink.messages` and processes on its own thread.
"""

from __future__ import annotations

import collections
import json
import logging
import queue
import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from cokoslam.errors import TransportError
from cokoslam.transport.link_model import LinkModel
from cokoslam.transport.messages import (
    AckMessage,
    DoneMessage,
    HeartbeatMessage,
    Message,
    PoseCorrectionMessage,
    SubmapMessage,
)
from cokoslam.transport.wire import WireError, WireLimits, decode, encode, parse_header, split_sizes

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
AGENT_KINDS = ("submap", "done", "heartbeat")  # agent -> server
SERVER_KINDS = ("ack", "poses")  # server -> agent
DONE_SUBMAP_ID = -1  # the submap id an ack for a DoneMessage carries

# Zenoh key-expression chunks must not contain '/', '*', '$', '?', '#'; we allow a safe subset.
_RUN_ID_RE = re.compile(r"^[A-Za-z0-9_.\-]{1,128}$")
_ENDPOINT_RE = re.compile(r"^[a-z][a-z0-9-]*/\S+$")
_INT_RE = re.compile(r"^(0|[1-9][0-9]{0,9})$")


# ----------------------------------------------------------------------------------------------
# key expressions
# ----------------------------------------------------------------------------------------------
def key_expr(run_id: str, agent_id: int, kind: str, submap_id: int | None = None) -> str:
    """The key expression of one message kind of one agent. `submap_id` is required for (only) submaps."""
    if not isinstance(run_id, str) or not _RUN_ID_RE.match(run_id):
        raise TransportError(f"run id {run_id!r} is not usable in a key expression (letters, digits, '_', '.', '-'; 1-128 chars)")
    if isinstance(agent_id, bool) or not isinstance(agent_id, int) or agent_id < 0:
        raise ValueError(f"agent id must be a non-negative integer, got {agent_id!r}")
    if kind not in AGENT_KINDS + SERVER_KINDS:
        raise ValueError(f"unknown message kind {kind!r}")
    if kind == "submap":
        if isinstance(submap_id, bool) or not isinstance(submap_id, int) or submap_id < 0:
            raise ValueError(f"a submap key needs a non-negative submap id, got {submap_id!r}")
        return f"coko/{run_id}/agent/{agent_id}/submap/{submap_id}"
    if submap_id is not None:
        raise ValueError(f"a {kind} key takes no submap id")
    return f"coko/{run_id}/agent/{agent_id}/{kind}"


@dataclass(frozen=True)
class KeyInfo:
    """What a received key expression says; `submap_id` is None except for submaps."""

    run_id: str
    agent_id: int
    kind: str
    submap_id: int | None


def parse_key(key: str) -> KeyInfo:
    """Parse a received key expression; anything not built by `key_expr` raises WireError('bad_key')."""
    parts = key.split("/") if isinstance(key, str) else []
    ok = len(parts) in (5, 6) and parts[0] == "coko" and parts[2] == "agent" and bool(_RUN_ID_RE.match(parts[1])) and bool(_INT_RE.match(parts[3]))
    if ok and len(parts) == 6:
        ok = parts[4] == "submap" and bool(_INT_RE.match(parts[5]))
    if ok and len(parts) == 5:
        ok = parts[4] in AGENT_KINDS + SERVER_KINDS and parts[4] != "submap"
    if not ok:
        raise WireError("bad_key", f"key expression {str(key)[:160]!r} is not a Coko key")
    submap_id = int(parts[5]) if len(parts) == 6 else None
    return KeyInfo(parts[1], int(parts[3]), parts[4], submap_id)


def check_key(key: str, msg: Message) -> KeyInfo:
    """Reject a message whose key disagrees with its own header (run, agent, kind, submap)."""
    info = parse_key(key)
    if info.run_id != msg.run_id or info.agent_id != msg.agent_id or info.kind != msg.kind:
        raise WireError("key_mismatch", f"key {key!r} carries a {msg.kind} of run {msg.run_id!r} agent {msg.agent_id}"[:200])
    if info.kind == "submap" and info.submap_id != msg.submap_id:
        raise WireError("key_mismatch", f"key {key!r} carries submap {msg.submap_id}")
    return info


def decode_checked(key: str, data: bytes, limits: WireLimits = WireLimits(), secret: bytes | None = None) -> Message:
    """`wire.decode` (verifying the signature when `secret` is given) plus `check_key`: the one call
    a receiver needs. Raises WireError."""
    msg = decode(data, limits, secret)
    check_key(key, msg)
    return msg


def message_hash(data: bytes) -> str:
    """The content hash in an encoded message's header (validates the frame and the hash)."""
    header, _ = parse_header(data)
    return header["content_hash"]


# ----------------------------------------------------------------------------------------------
# byte counting
# ----------------------------------------------------------------------------------------------
class ByteCounter:
    """Per message kind: {"messages", "payload", "framing", "resent"} of what was put on the wire.

    "payload" and "framing" are bytes (`wire.split_sizes`), "resent" counts the transmissions that
    were resends (they are included in "messages" and in the bytes too). A message the link model
    dropped never reached the wire and is not counted here (the link model counts it). Thread-safe.
    """

    FIELDS = ("messages", "payload", "framing", "resent")

    def __init__(self, kinds: tuple[str, ...]) -> None:
        self._lock = threading.Lock()
        self._counts = {k: dict.fromkeys(self.FIELDS, 0) for k in kinds}

    def add(self, kind: str, data: bytes, resent: bool = False) -> None:
        framing, payload = split_sizes(data)
        with self._lock:
            c = self._counts.setdefault(kind, dict.fromkeys(self.FIELDS, 0))
            c["messages"] += 1
            c["payload"] += payload
            c["framing"] += framing
            c["resent"] += int(resent)

    def __getitem__(self, kind: str) -> dict[str, int]:
        with self._lock:
            return dict(self._counts[kind])

    def as_dict(self) -> dict:
        """{kind: {messages, payload, framing, resent, bytes}, ..., "total": bytes of every kind, "messages": count}.

        The totals are plain integers so that every dict-valued entry is a message kind.
        """
        with self._lock:
            out: dict = {k: dict(v, bytes=v["payload"] + v["framing"]) for k, v in self._counts.items()}
        out["total"] = sum(v["bytes"] for v in out.values())
        out["messages"] = sum(v["messages"] for k, v in out.items() if k != "total")
        return out


# ----------------------------------------------------------------------------------------------
# Zenoh sessions
# ----------------------------------------------------------------------------------------------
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
                raise TransportError(f"{self.user_file}: not a valid Zenoh config ({_short(exc)})") from None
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


def _open_client(endpoint: str, connect_timeout_s: float, zenoh_config: Path | str | None = None) -> zenoh.Session:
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
        raise TransportError(f"cannot reach the Coko server at {endpoint} within {connect_timeout_s:g} s ({_short(exc)})") from None


def _open_router(listen: str, max_message_bytes: int, zenoh_config: Path | str | None = None) -> zenoh.Session:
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
        raise TransportError(f"cannot listen on {listen} ({_short(exc)})") from None


def _short(exc: Exception) -> str:
    """Zenoh errors carry Rust source locations; keep the first clause on one line."""
    text = " ".join(str(exc).split())
    return text.split(" at /")[0][:200]


# ----------------------------------------------------------------------------------------------
# agent side
# ----------------------------------------------------------------------------------------------
@dataclass
class _Pending:
    """One message in the outbox: its exact bytes and when it was last attempted."""

    kind: str
    submap_id: int  # DONE_SUBMAP_ID for the done message
    key: str
    data: bytes
    content_hash: str
    last_attempt: float
    attempts: int = 1


class AgentLink:
    """The agent's end: publishes submaps / done / heartbeats, receives acks and pose corrections.

    A background thread (started in the constructor, stopped by `close`) resends unacked messages
    every `ack_timeout_s` and sends a heartbeat every `heartbeat_s`; we chose a thread over a
    `pump()` because the agent's main loop is busy mapping for seconds at a time and heartbeats
    must not wait for it. `link` (a LinkModel) is applied before every put, resends included.
    `on_acked(kind, submap_id, content_hash)` is called (on a Zenoh thread) when a pending message
    is acknowledged; the agent node records acks there for `--resume`. `requeue_submap` puts a
    stored submap back into the outbox after a restart.
    """

    def __init__(
        self,
        endpoint: str,
        run_id: str,
        agent_id: int,
        precision: str = "fp32",
        ack_timeout_s: float = 5.0,
        heartbeat_s: float = 1.0,
        link: LinkModel | None = None,
        connect_timeout_s: float = 30.0,
        secret: bytes | None = None,
        zenoh_config: Path | str | None = None,
        on_acked: Callable[[str, int, str], None] | None = None,
    ) -> None:
        if precision not in ("fp32", "fp16"):
            raise ValueError(f"precision must be fp32 or fp16, got {precision!r}")
        if ack_timeout_s <= 0 or heartbeat_s <= 0:
            raise ValueError("ack_timeout_s and heartbeat_s must be positive")
        self.endpoint = endpoint
        self.run_id = run_id
        self.agent_id = agent_id
        self.precision = precision
        self.ack_timeout_s = float(ack_timeout_s)
        self.heartbeat_s = float(heartbeat_s)
        self.link = link
        self.on_acked = on_acked  # (kind, submap id, hash) of each newly acked message, on a Zenoh thread
        self.secret = secret  # signs what we send; acks and poses must then be signed too
        self.status = "mapping"  # reported in heartbeats; "done" after send_done
        self.bytes = ByteCounter(AGENT_KINDS)
        self.conflicts: list[tuple[int, str, str]] = []  # (submap id, our hash, server's hash)
        self._ack_key = key_expr(run_id, agent_id, "ack")  # also validates run and agent ids
        self._poses_key = key_expr(run_id, agent_id, "poses")
        self._outbox: dict[tuple[str, int], _Pending] = {}
        self._cond = threading.Condition()
        self._poses: queue.Queue[PoseCorrectionMessage] = queue.Queue()
        self._heartbeat_seq = 0
        self._stop = threading.Event()
        self._closed = False

        self._session = _open_client(endpoint, connect_timeout_s, zenoh_config)
        try:
            self._subs = [
                self._session.declare_subscriber(self._ack_key, self._on_ack),
                self._session.declare_subscriber(self._poses_key, self._on_poses),
            ]
        except Exception:
            self._session.close()
            raise
        self._send_heartbeat()
        self._thread = threading.Thread(target=self._run, name=f"coko-agent-{agent_id}-link", daemon=True)
        self._thread.start()
        log.info("agent %d connected to %s (run %s)", agent_id, endpoint, run_id)

    # -- sending ---------------------------------------------------------------------------------
    def send_submap(self, msg: SubmapMessage) -> str:
        """Encode, keep in the outbox until acked, publish once now. Returns the content hash."""
        self._check_own(msg)
        return self._enqueue("submap", msg.submap_id, key_expr(self.run_id, self.agent_id, "submap", msg.submap_id), encode(msg, self.precision, self.secret))

    def send_done(self, msg: DoneMessage) -> str:
        """Like `send_submap`: the done message stays in the outbox until the server acks it."""
        self._check_own(msg)
        self.status = "done"
        return self._enqueue("done", DONE_SUBMAP_ID, key_expr(self.run_id, self.agent_id, "done"), encode(msg, self.precision, self.secret))

    def requeue_submap(self, data: bytes) -> str:
        """Put an already encoded submap of this agent (its own stored copy, after a restart) back
        into the outbox; it is sent now and resent until acked. Returns the content hash."""
        header, _ = parse_header(data)
        if header["kind"] != "submap" or header["run_id"] != self.run_id or header["agent_id"] != self.agent_id:
            raise ValueError(f"not a submap of run {self.run_id!r} agent {self.agent_id}: {header['kind']} of agent {header['agent_id']}")
        submap_id = int(header["submap_id"])
        return self._enqueue("submap", submap_id, key_expr(self.run_id, self.agent_id, "submap", submap_id), data)

    def _check_own(self, msg: Message) -> None:
        if msg.run_id != self.run_id or msg.agent_id != self.agent_id:
            raise ValueError(f"message of run {msg.run_id!r} agent {msg.agent_id} sent on the link of run {self.run_id!r} agent {self.agent_id}")

    def _enqueue(self, kind: str, submap_id: int, key: str, data: bytes) -> str:
        if self._closed:
            raise TransportError(f"the link to {self.endpoint} is closed")
        content_hash = message_hash(data)
        with self._cond:
            old = self._outbox.get((kind, submap_id))
            if old is not None and old.content_hash == content_hash:
                return content_hash  # already pending; the resend thread takes care of it
            if old is not None:
                log.warning("agent %d: %s %d re-sent with different content; replacing the unacked version", self.agent_id, kind, submap_id)
            self._outbox[(kind, submap_id)] = _Pending(kind, submap_id, key, data, content_hash, time.monotonic())
        self._transmit(kind, key, data, resent=False)
        return content_hash

    def _transmit(self, kind: str, key: str, data: bytes, resent: bool) -> bool:
        """One attempt through the link model, which may drop, duplicate or hold it back (a held
        message is put after the next one); what it lets through is put and counted."""
        item = (kind, key, data, resent)
        to_put = [item] if self.link is None else self.link.route(item, len(data))
        delivered = bool(to_put)
        for it in to_put:
            delivered = self._put(*it) and delivered
        return delivered

    def _put(self, kind: str, key: str, data: bytes, resent: bool) -> bool:
        try:
            congestion = zenoh.CongestionControl.DROP if kind == "heartbeat" else zenoh.CongestionControl.BLOCK
            self._session.put(key, data, congestion_control=congestion)
        except zenoh.ZError as exc:
            log.warning("agent %d: put on %s failed (%s); will retry", self.agent_id, key, _short(exc))
            return False
        self.bytes.add(kind, data, resent)
        return True

    def _send_heartbeat(self) -> None:
        msg = HeartbeatMessage(self.run_id, self.agent_id, self._heartbeat_seq, self.status)
        self._heartbeat_seq += 1
        self._transmit("heartbeat", key_expr(self.run_id, self.agent_id, "heartbeat"), encode(msg, secret=self.secret), resent=False)

    def _run(self) -> None:
        """Resend what is unacked after ack_timeout_s; heartbeat every heartbeat_s."""
        tick = min(0.25, max(0.01, min(self.ack_timeout_s, self.heartbeat_s) / 4))
        next_heartbeat = time.monotonic() + self.heartbeat_s
        while not self._stop.wait(tick):
            now = time.monotonic()
            with self._cond:
                due = [p for p in self._outbox.values() if now - p.last_attempt >= self.ack_timeout_s]
                for p in due:
                    p.last_attempt = now
                    p.attempts += 1
            for p in due:
                log.debug("agent %d: resending %s %d (attempt %d)", self.agent_id, p.kind, p.submap_id, p.attempts)
                self._transmit(p.kind, p.key, p.data, resent=True)
            if now >= next_heartbeat:
                next_heartbeat = now + self.heartbeat_s
                self._send_heartbeat()

    # -- receiving (Zenoh threads) ---------------------------------------------------------------
    def _on_ack(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_checked(str(sample.key_expr), sample.payload.to_bytes(), secret=self.secret)
            if not isinstance(msg, AckMessage):
                raise WireError("bad_kind", f"a {msg.kind} on the ack key")
        except WireError as exc:
            log.warning("agent %d: ignoring a bad ack: %s", self.agent_id, exc)
            return
        kind = "done" if msg.submap_id == DONE_SUBMAP_ID else "submap"
        with self._cond:
            pending = self._outbox.get((kind, msg.submap_id))
            if pending is None:
                return  # a late ack for a resend that was already acked
            if pending.content_hash != msg.content_hash:
                # The server holds another version of this submap and keeps it; resending cannot change that.
                log.warning("agent %d: server holds a different version of %s %d (%s, ours %s); giving up on ours",
                            self.agent_id, kind, msg.submap_id, msg.content_hash[:19], pending.content_hash[:19])
                self.conflicts.append((msg.submap_id, pending.content_hash, msg.content_hash))
            del self._outbox[(kind, msg.submap_id)]
            self._cond.notify_all()
        if self.on_acked is not None:
            try:
                self.on_acked(kind, msg.submap_id, msg.content_hash)
            except Exception:  # noqa: BLE001 - a Zenoh thread must not die; the agent re-sends what it did not record
                log.exception("agent %d: recording the ack of %s %d failed", self.agent_id, kind, msg.submap_id)

    def _on_poses(self, sample: zenoh.Sample) -> None:
        try:
            msg = decode_checked(str(sample.key_expr), sample.payload.to_bytes(), secret=self.secret)
            if not isinstance(msg, PoseCorrectionMessage):
                raise WireError("bad_kind", f"a {msg.kind} on the poses key")
        except WireError as exc:
            log.warning("agent %d: ignoring a bad pose correction: %s", self.agent_id, exc)
            return
        self._poses.put(msg)

    # -- waiting ---------------------------------------------------------------------------------
    def pending(self) -> list[tuple[str, int]]:
        """(kind, submap id) of every message still waiting for its ack."""
        with self._cond:
            return sorted(self._outbox)

    def wait_all_acked(self, timeout_s: float) -> bool:
        """True once the outbox is empty; False if `timeout_s` passes first."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._outbox, timeout=timeout_s)

    def wait_poses(self, timeout_s: float) -> PoseCorrectionMessage | None:
        """The newest pose correction received (waiting up to `timeout_s` for one), or None.

        A correction holds all of the agent's submaps, so older queued ones are superseded and dropped.
        """
        try:
            msg = self._poses.get(timeout=max(0.0, timeout_s))
        except queue.Empty:
            return None
        while True:
            try:
                msg = self._poses.get_nowait()
            except queue.Empty:
                return msg

    def bytes_report(self) -> dict:
        """`bytes.as_dict()` plus "link": the link model's totals (simulated seconds, attempts, drops) or None."""
        return self.bytes.as_dict() | {"link": None if self.link is None else self.link.as_dict()}

    # -- lifetime --------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop the resend thread and close the session. Unacked messages are dropped (logged)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._thread.join(timeout=5.0)
        left = self.pending()
        if left:
            log.warning("agent %d: closing with %d unacked message(s): %s", self.agent_id, len(left), left[:5])
        for item in self.link.flush() if self.link is not None else []:
            self._put(*item)  # held back by a reorder: late, not lost
        for sub in self._subs:
            sub.undeclare()
        self._session.close()

    def __enter__(self) -> AgentLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# server side
# ----------------------------------------------------------------------------------------------
class ServerLink:
    """The server's end: a Zenoh router listening on `listen`, subscribed to every agent's messages.

    Received (key, raw bytes) pairs are either handed to `on_message` (called on a Zenoh thread; an
    exception is logged, never propagated) or, when `on_message` is None, queued for the server's
    main loop to take with `next_message` / `messages`. Nothing is decoded here: the receiver calls
    `decode_checked` (or `SubmapStore.put(data, key=key)`), which verifies signatures; `secret` here
    only signs the acks and pose corrections sent. A message identical to one still waiting
    in the queue under the same key (an agent's resend while the server is busy) is not queued
    twice, so a slow server does not pile up copies of large submaps.
    """

    def __init__(
        self,
        listen: str = DEFAULT_ENDPOINT,
        run_id: str | None = None,
        on_message: Callable[[str, bytes], None] | None = None,
        max_message_bytes: int = WireLimits().max_message_bytes,
        secret: bytes | None = None,
        zenoh_config: Path | str | None = None,
        ack_link: LinkModel | None = None,
    ) -> None:
        self.listen = listen
        self.ack_link = ack_link  # fault injection on the acks (loss, duplication, reordering)
        self.secret = secret
        self.run_id = run_id
        self.on_message = on_message
        self.bytes = ByteCounter(SERVER_KINDS)
        self.stats = {"received": 0, "bad_key": 0, "duplicates_skipped": 0, "callback_errors": 0}
        self._pattern = f"coko/{'*' if run_id is None else run_id}/agent/*/**"
        if run_id is not None:
            key_expr(run_id, 0, "done")  # validates the run id
        self._queue: collections.deque[tuple[str, bytes]] = collections.deque()
        self._queued: dict[str, bytes] = {}  # key -> the newest bytes waiting under it
        self._cond = threading.Condition()
        self._closed = False
        self._session = _open_router(listen, max_message_bytes, zenoh_config)
        try:
            # REMOTE only: the server's own acks and poses match the pattern too.
            self._sub = self._session.declare_subscriber(self._pattern, self._on_sample, allowed_origin=zenoh.Locality.REMOTE)
        except Exception:
            self._session.close()
            raise
        log.info("server listening on %s (%s)", listen, self._pattern)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """Runs on a Zenoh thread: filter by key, then enqueue or call back. Never raises."""
        try:
            key = str(sample.key_expr)
            try:
                info = parse_key(key)
            except WireError as exc:
                self._count("bad_key")
                log.warning("server: ignoring a message: %s", exc)
                return
            if info.kind not in AGENT_KINDS:
                return  # another server's ack or poses: not for us
            data = sample.payload.to_bytes()
            self._count("received")
            if self.on_message is not None:
                self.on_message(key, data)
                return
            with self._cond:
                if self._queued.get(key) == data:
                    self.stats["duplicates_skipped"] += 1
                    return
                self._queue.append((key, data))
                self._queued[key] = data
                self._cond.notify()
        except Exception:
            self._count("callback_errors")
            log.exception("server: error while handling a message on %s", getattr(sample, "key_expr", "?"))

    def _count(self, name: str) -> None:
        with self._cond:
            self.stats[name] += 1

    def next_message(self, timeout_s: float) -> tuple[str, bytes] | None:
        """The oldest queued (key, bytes), waiting up to `timeout_s`; None if nothing came."""
        with self._cond:
            if not self._cond.wait_for(lambda: bool(self._queue), timeout=max(0.0, timeout_s)):
                return None
            key, data = self._queue.popleft()
            if self._queued.get(key) is data:
                del self._queued[key]
            return key, data

    def messages(self, timeout_s: float) -> list[tuple[str, bytes]]:
        """Everything queued, in arrival order, after waiting up to `timeout_s` for the first one."""
        first = self.next_message(timeout_s)
        if first is None:
            return []
        out = [first]
        while (item := self.next_message(0.0)) is not None:
            out.append(item)
        return out

    def send_ack(self, msg: AckMessage) -> None:
        """Acknowledge a stored submap (or a done message, submap_id = -1) to its agent."""
        self._send("ack", msg)

    def send_poses(self, msg: PoseCorrectionMessage) -> None:
        """Send an agent its corrected submap anchor poses."""
        self._send("poses", msg)

    def _send(self, kind: str, msg: AckMessage | PoseCorrectionMessage) -> None:
        if self._closed:
            raise TransportError(f"the server link on {self.listen} is closed")
        if msg.kind != kind:
            raise TypeError(f"expected a {kind} message, got {msg.kind}")
        if self.run_id is not None and msg.run_id != self.run_id:
            raise ValueError(f"message of run {msg.run_id!r} on the server of run {self.run_id!r}")
        data = encode(msg, secret=self.secret)
        item = (kind, key_expr(msg.run_id, msg.agent_id, kind), data)
        # Faults apply to acks only: pose corrections are sent once at the end and have no resend.
        for it in [item] if self.ack_link is None or kind != "ack" else self.ack_link.route(item, len(data)):
            self._put(*it)

    def _put(self, kind: str, key: str, data: bytes) -> None:
        try:
            self._session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot send a {kind} to {key} ({_short(exc)})") from None
        self.bytes.add(kind, data)

    def bytes_report(self) -> dict:
        """What the server put on the wire (acks, poses): `bytes.as_dict()`."""
        return self.bytes.as_dict()

    def close(self) -> None:
        if self._closed:
            return
        for item in self.ack_link.flush() if self.ack_link is not None else []:
            try:
                self._put(*item)  # an ack held back by a reorder: late, not lost
            except TransportError as exc:
                log.warning("server: %s", exc)
        self._closed = True
        self._sub.undeclare()
        self._session.close()

    def __enter__(self) -> ServerLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
