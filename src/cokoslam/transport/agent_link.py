"""The agent's end of the Zenoh transport: outbox, resends, heartbeats, acks and pose corrections.

Delivery agent -> server is at-least-once: `AgentLink` keeps every submap and its done message in
an outbox until an ack with the same (agent, submap, content hash) comes back, and a background
thread resends what is unacked after `ack_timeout_s`. An ack for a done message carries
submap_id = -1 and the done message's content hash. The server deduplicates
(`cokoslam.server.store`).

Delivery server -> agent of pose corrections is at-least-once too: the server resends a
correction (with a bounded backoff) until this agent's heartbeats report its version
(`HeartbeatMessage.poses_version`); a heartbeat goes out at once whenever a correction arrives.
The agent applies only versions newer than the last one it applied: a repeated or older version
is confirmed again and otherwise ignored (counted in `bytes_report()["poses"]`).

Submaps are encoded once, by the caller (`send_encoded`): the exact bytes stored in the run
folder are the ones sent and re-sent, so with an HMAC secret a resumed agent re-sends signed bytes.

Threads: Zenoh calls subscriber callbacks on its own threads; ours only decode an ack or a pose
correction and update a dict or a queue.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from cokoslam.errors import TransportError
from cokoslam.transport.counters import ByteCounter
from cokoslam.transport.encoding import GAUSSIAN_CODECS, PRECISIONS, encode
from cokoslam.transport.frame import parse_header
from cokoslam.transport.keys import AGENT_KINDS, DONE_SUBMAP_ID, decode_checked, key_expr, message_hash
from cokoslam.transport.limits import WireError
from cokoslam.transport.link_model import LinkModel
from cokoslam.transport.messages import AckMessage, DoneMessage, HeartbeatMessage, Message, PoseCorrectionMessage, SubmapMessage
from cokoslam.transport.session import open_client, short_error

log = logging.getLogger(__name__)

DENIED_AFTER_ATTEMPTS = 4  # unacked after this many puts while other messages get acked: denied (counted, logged once)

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
    first_attempt: float = 0.0


class AgentLink:
    """The agent's end: publishes submaps / done / heartbeats, receives acks and pose corrections.

    A background thread (started in the constructor, stopped by `close`) resends unacked messages
    every `ack_timeout_s` and sends a heartbeat every `heartbeat_s`; we chose a thread over a
    `pump()` because the agent's main loop is busy mapping for seconds at a time and heartbeats
    must not wait for it. `link` (a LinkModel) is applied before every put, resends included. A message still unacked
    after DENIED_AFTER_ATTEMPTS puts while others were acked since it was first sent is counted as
    denied (`bytes["submap"]["denied"]`, logged once per key) and still resent.
    `on_acked(kind, submap_id, content_hash)` is called (on a Zenoh thread) when a pending message
    is acknowledged; the agent node records acks there for `--resume`. `send_encoded` sends the
    bytes the agent stored (its run folder copy); `requeue_submap` puts a stored submap back into
    the outbox after a restart.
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
        gaussian_codec: str = "float",
    ) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision must be fp32 or fp16, got {precision!r}")
        if gaussian_codec not in GAUSSIAN_CODECS:
            raise ValueError(f"gaussian_codec must be float or quantized, got {gaussian_codec!r}")
        if ack_timeout_s <= 0 or heartbeat_s <= 0:
            raise ValueError("ack_timeout_s and heartbeat_s must be positive")
        self.endpoint = endpoint
        self.run_id = run_id
        self.agent_id = agent_id
        self.precision = precision
        self.gaussian_codec = gaussian_codec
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
        self.poses_version = 0  # the newest pose correction applied; reported in heartbeats (the ack)
        self.poses_stats = {"received": 0, "applied": 0, "ignored": 0}
        self._last_ack = float("-inf")  # monotonic time of the last ack of a pending message
        self._heartbeat_now = threading.Event()  # a pose correction arrived: confirm it at once
        self._heartbeat_seq = 0
        self._stop = threading.Event()
        self._closed = False

        self._session = open_client(endpoint, connect_timeout_s, zenoh_config)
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
        """Encode (with this link's precision, Gaussian codec and secret), then `send_encoded`. Returns the content hash."""
        self._check_own(msg)
        return self.send_encoded(encode(msg, self.precision, self.secret, gaussian_codec=self.gaussian_codec))

    def send_done(self, msg: DoneMessage) -> str:
        """Like `send_submap`: the done message stays in the outbox until the server acks it."""
        self._check_own(msg)
        self.status = "done"
        return self._enqueue("done", DONE_SUBMAP_ID, key_expr(self.run_id, self.agent_id, "done"), encode(msg, self.precision, self.secret))

    def send_encoded(self, data: bytes) -> str:
        """Keep an encoded submap of this agent in the outbox until acked and publish it once now;
        the bytes are sent as they are (the agent encodes each submap once). With a secret they must
        carry its signature (WireError `unsigned` / `bad_signature` otherwise: the server would
        refuse them). Returns the content hash."""
        header, _ = parse_header(data, secret=self.secret)
        if header["kind"] != "submap" or header["run_id"] != self.run_id or header["agent_id"] != self.agent_id:
            raise ValueError(f"not a submap of run {self.run_id!r} agent {self.agent_id}: {header['kind']} of agent {header['agent_id']}")
        submap_id = int(header["submap_id"])
        return self._enqueue("submap", submap_id, key_expr(self.run_id, self.agent_id, "submap", submap_id), data)

    def requeue_submap(self, data: bytes) -> str:
        """Put an already encoded submap of this agent (its own stored copy, after a restart) back
        into the outbox: `send_encoded`."""
        return self.send_encoded(data)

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
            now = time.monotonic()
            self._outbox[(kind, submap_id)] = _Pending(kind, submap_id, key, data, content_hash, now, first_attempt=now)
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
            log.warning("agent %d: put on %s failed (%s); will retry", self.agent_id, key, short_error(exc))
            return False
        self.bytes.add(kind, data, resent)
        return True

    def _send_heartbeat(self) -> None:
        msg = HeartbeatMessage(self.run_id, self.agent_id, self._heartbeat_seq, self.status, self.poses_version)
        self._heartbeat_seq += 1
        self._transmit("heartbeat", key_expr(self.run_id, self.agent_id, "heartbeat"), encode(msg, secret=self.secret), resent=False)

    def _run(self) -> None:
        """Resend what is unacked after ack_timeout_s; heartbeat every heartbeat_s, and at once
        when a pose correction arrived (that heartbeat confirms it)."""
        tick = min(0.25, max(0.01, min(self.ack_timeout_s, self.heartbeat_s) / 4))
        next_heartbeat = time.monotonic() + self.heartbeat_s
        while not self._stop.wait(tick):
            now = time.monotonic()
            with self._cond:
                due = [p for p in self._outbox.values() if now - p.last_attempt >= self.ack_timeout_s]
                for p in due:
                    p.last_attempt = now
                    p.attempts += 1
                last_ack = self._last_ack
            for p in due:
                log.debug("agent %d: resending %s %d (attempt %d)", self.agent_id, p.kind, p.submap_id, p.attempts)
                if p.attempts >= DENIED_AFTER_ATTEMPTS and last_ack > p.first_attempt:
                    self.bytes.deny(p.kind, p.key, f"{p.attempts} puts unacknowledged while the server acknowledged others")
                self._transmit(p.kind, p.key, p.data, resent=True)
            if self._heartbeat_now.is_set():
                self._heartbeat_now.clear()
                next_heartbeat = now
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
            self._last_ack = time.monotonic()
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
        with self._cond:
            self.poses_stats["received"] += 1
            fresh = msg.version > self.poses_version
            if fresh:
                self.poses_version = msg.version
                self.poses_stats["applied"] += 1
            else:
                self.poses_stats["ignored"] += 1
        self._heartbeat_now.set()  # confirm (again): the server resends until it hears our version
        if fresh:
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

        Each version comes out at most once. A correction holds all of the agent's submaps, so
        older queued ones are superseded and dropped.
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

    def linger(self, seconds: float) -> None:
        """Stay connected for `seconds`, heartbeating (so the server hears the pose version we
        applied even if a confirmation was lost) and confirming any resent correction."""
        self._stop.wait(max(0.0, seconds))

    def poses_report(self) -> dict:
        """Pose corrections received, applied, ignored (repeated or older versions) and the version applied."""
        with self._cond:
            return dict(self.poses_stats, version=self.poses_version)

    def bytes_report(self) -> dict:
        """`bytes.as_dict()` plus "link": the link model's totals (simulated seconds, attempts,
        drops) or None, and "denied_keys" (see `ByteCounter.deny`)."""
        return self.bytes.as_dict() | {"link": None if self.link is None else self.link.as_dict(), "denied_keys": self.bytes.denied_keys}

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

