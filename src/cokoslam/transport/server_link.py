"""The server's end of the Zenoh transport: receive every agent's messages, send acks and pose
corrections, and deliver the pose corrections at least once.

Received (key, raw bytes) pairs are queued for the server's main loop (`next_message` /
`messages`) or handed to a callback; nothing is decoded here (the receiver verifies signatures).

Pose corrections: `send_poses` keeps each agent's newest correction pending and `resend_poses`
(called by the server's loop) resends it after `resend_s`, doubling the wait up to
`MAX_BACKOFF_FACTOR` x `resend_s` (a bounded backoff), until `confirm_poses` hears that agent's
heartbeat report the version. An agent heard from (`heard_from`) since a correction was first
sent that still has not confirmed it after DENIED_AFTER_ATTEMPTS puts counts as denied
(`bytes["poses"]["denied"]`, logged once per key): Zenoh drops a put its access control denies
without telling the sender. `ack_link` (a LinkModel) injects faults into acks and pose corrections.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import zenoh

from cokoslam.errors import TransportError
from cokoslam.transport.counters import ByteCounter
from cokoslam.transport.encoding import encode
from cokoslam.transport.keys import AGENT_KINDS, SERVER_KINDS, key_expr, parse_key
from cokoslam.transport.limits import WireError, WireLimits
from cokoslam.transport.link_model import LinkModel
from cokoslam.transport.messages import AckMessage, PoseCorrectionMessage
from cokoslam.transport.session import DEFAULT_ENDPOINT, open_router, short_error

log = logging.getLogger(__name__)

MAX_BACKOFF_FACTOR = 8  # a pose correction is resent at most every 8 x resend_s
DENIED_AFTER_ATTEMPTS = 4


@dataclass
class _PendingPoses:
    """An agent's newest pose correction, until its heartbeat reports the version."""

    version: int
    key: str
    data: bytes
    first_sent: float
    next_due: float
    wait_s: float
    attempts: int = 1


class ServerLink:
    """The server's end: a Zenoh router listening on `listen`, subscribed to every agent's messages.

    Received (key, raw bytes) pairs are either handed to `on_message` (called on a Zenoh thread; an
    exception is logged, never propagated) or, when `on_message` is None, queued for the server's
    main loop to take with `next_message` / `messages`. Nothing is decoded here: the receiver calls
    `decode_checked` (or `SubmapStore.put(data, key=key)`), which verifies signatures; `secret` here
    only signs the acks and pose corrections sent. Pose corrections are resent until confirmed
    (module docstring); `resend_s` is the first wait. A message identical to one still waiting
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
        resend_s: float = 5.0,
    ) -> None:
        if resend_s <= 0:
            raise ValueError("resend_s must be positive")
        self.listen = listen
        self.ack_link = ack_link  # fault injection on acks and pose corrections (loss, duplication, reordering)
        self.resend_s = float(resend_s)  # first wait before a pose correction is resent
        self._poses: dict[int, _PendingPoses] = {}  # agent -> its unconfirmed correction
        self._poses_confirmed: dict[int, int] = {}  # agent -> newest version its heartbeats reported
        self._heard: dict[int, float] = {}  # agent -> monotonic time of its last heartbeat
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
        self._session = open_router(listen, max_message_bytes, zenoh_config)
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
        """Send an agent its corrected submap anchor poses, and resend them (`resend_poses`) until
        its heartbeats confirm the version. A newer version replaces an unconfirmed older one."""
        data = self._send("poses", msg)
        if self._poses_confirmed.get(msg.agent_id, 0) >= msg.version:
            return
        now = time.monotonic()
        with self._cond:
            old = self._poses.get(msg.agent_id)
            if old is None or old.version <= msg.version:
                self._poses[msg.agent_id] = _PendingPoses(msg.version, key_expr(msg.run_id, msg.agent_id, "poses"), data, now,
                                                          now + self.resend_s, self.resend_s)

    def heard_from(self, agent_id: int) -> None:
        """The agent is alive (the server's loop got its heartbeat)."""
        with self._cond:
            self._heard[agent_id] = time.monotonic()

    def confirm_poses(self, agent_id: int, version: int) -> bool:
        """The agent reports it applied pose correction `version`; True when that settles the pending one."""
        with self._cond:
            self._poses_confirmed[agent_id] = max(version, self._poses_confirmed.get(agent_id, 0))
            pending = self._poses.get(agent_id)
            if pending is None or version < pending.version:
                return False
            del self._poses[agent_id]
            return True

    def resend_poses(self) -> int:
        """Resend every pose correction whose wait ran out (then wait twice as long, up to
        MAX_BACKOFF_FACTOR x resend_s); returns how many were resent."""
        now = time.monotonic()
        with self._cond:
            due = [(a, p) for a, p in self._poses.items() if now >= p.next_due]
            for _, p in due:
                p.attempts += 1
                p.wait_s = min(2 * p.wait_s, MAX_BACKOFF_FACTOR * self.resend_s)
                p.next_due = now + p.wait_s
            heard = dict(self._heard)
        for agent_id, p in due:
            if p.attempts > DENIED_AFTER_ATTEMPTS and heard.get(agent_id, float("-inf")) > p.first_sent:
                self.bytes.deny("poses", p.key, f"agent {agent_id} is heartbeating but never confirmed version {p.version} "
                                                f"after {p.attempts - 1} puts")
            log.debug("server: resending pose correction %d to agent %d (attempt %d)", p.version, agent_id, p.attempts)
            self._route("poses", p.key, p.data, resent=True)
        return len(due)

    def poses_pending(self) -> dict[int, int]:
        """{agent: version} of the pose corrections not confirmed yet."""
        with self._cond:
            return {a: p.version for a, p in sorted(self._poses.items())}

    def last_heard(self, agent_id: int) -> float | None:
        """Monotonic time of the agent's last heartbeat (`heard_from`), or None."""
        with self._cond:
            return self._heard.get(agent_id)

    def _send(self, kind: str, msg: AckMessage | PoseCorrectionMessage) -> bytes:
        if self._closed:
            raise TransportError(f"the server link on {self.listen} is closed")
        if msg.kind != kind:
            raise TypeError(f"expected a {kind} message, got {msg.kind}")
        if self.run_id is not None and msg.run_id != self.run_id:
            raise ValueError(f"message of run {msg.run_id!r} on the server of run {self.run_id!r}")
        data = encode(msg, secret=self.secret)
        self._route(kind, key_expr(msg.run_id, msg.agent_id, kind), data)
        return data

    def _route(self, kind: str, key: str, data: bytes, resent: bool = False) -> None:
        """One attempt through the fault model (which may drop, duplicate or hold it back)."""
        item = (kind, key, data, resent)
        for it in [item] if self.ack_link is None else self.ack_link.route(item, len(data)):
            self._put(*it)

    def _put(self, kind: str, key: str, data: bytes, resent: bool = False) -> None:
        try:
            self._session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError as exc:
            raise TransportError(f"cannot send a {kind} to {key} ({short_error(exc)})") from None
        self.bytes.add(kind, data, resent)

    def bytes_report(self) -> dict:
        """What the server put on the wire (acks, poses): `bytes.as_dict()`, plus "denied_keys"."""
        return self.bytes.as_dict() | {"denied_keys": self.bytes.denied_keys}

    def close(self) -> None:
        if self._closed:
            return
        for item in self.ack_link.flush() if self.ack_link is not None else []:
            try:
                self._put(*item)  # held back by a reorder: late, not lost
            except TransportError as exc:
                log.warning("server: %s", exc)
        self._closed = True
        self._sub.undeclare()
        self._session.close()

    def __enter__(self) -> ServerLink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
