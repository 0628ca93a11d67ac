"""What a link put on the wire, per message kind (bytes.json, server.json `transport.sent`)."""

from __future__ import annotations

import logging
import threading

from cokoslam.transport.frame import split_sizes

log = logging.getLogger(__name__)


class ByteCounter:
    """Per message kind: {"messages", "payload", "framing", "resent", "denied"} of what was put on the wire.

    "payload" and "framing" are bytes (`frame.split_sizes`), "resent" counts the transmissions that
    were resends (they are included in "messages" and in the bytes too). A message the link model
    dropped never reached the wire and is not counted here (the link model counts it). "denied"
    counts the keys whose puts Zenoh accepted but that never got through although the other end was
    alive (the signature of a put denied by access control, which Zenoh drops without telling the
    sender); `deny` counts and logs each key once. Thread-safe.
    """

    FIELDS = ("messages", "payload", "framing", "resent", "denied")

    def __init__(self, kinds: tuple[str, ...]) -> None:
        self._lock = threading.Lock()
        self._counts = {k: dict.fromkeys(self.FIELDS, 0) for k in kinds}
        self._denied_keys: set[str] = set()

    def add(self, kind: str, data: bytes, resent: bool = False) -> None:
        framing, payload = split_sizes(data)
        with self._lock:
            c = self._counts.setdefault(kind, dict.fromkeys(self.FIELDS, 0))
            c["messages"] += 1
            c["payload"] += payload
            c["framing"] += framing
            c["resent"] += int(resent)

    def deny(self, kind: str, key: str, why: str) -> bool:
        """Count `key` as denied (once per key) and log it once; True the first time."""
        with self._lock:
            if key in self._denied_keys:
                return False
            self._denied_keys.add(key)
            self._counts.setdefault(kind, dict.fromkeys(self.FIELDS, 0))["denied"] += 1
        log.warning("puts on %s do not get through (%s): denied by Zenoh access control?", key, why)
        return True

    @property
    def denied_keys(self) -> list[str]:
        with self._lock:
            return sorted(self._denied_keys)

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

