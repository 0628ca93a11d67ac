"""A simulated link (rate limit, message loss, duplication, reordering) applied on the agent side (DESIGN §6).

The model answers "how long would this message take on a link of R Mbit/s, and was it lost?".
It does not sleep by default: runs stay fast and the simulated time is reported next to the bytes,
so a bandwidth budget can be evaluated on loopback. A lost message is not put on the wire; the
agent's resend-after-timeout then recovers it, exactly as it would recover a real loss.

Fault injection (`route`): besides loss, a message can be duplicated (put twice) or reordered
(held back and put right after the next message that goes through the model). The same model can
sit in front of the server's acks (`ServerLink(ack_link=...)`), so lost acks cause resends too.
"""

from __future__ import annotations

import threading
import time

import numpy as np


class LinkModel:
    """Rate limit (`rate_mbit`, None = unlimited), i.i.d. message loss, duplication and reordering
    with a seeded RNG.

    `realtime=True` makes `transmit` sleep for the simulated time (for demos); the default only reports it.
    Thread-safe: an agent link transmits from its caller thread and from its resend thread.
    """

    def __init__(self, rate_mbit: float | None = None, loss: float = 0.0, seed: int = 0, realtime: bool = False,
                 duplicate: float = 0.0, reorder: float = 0.0) -> None:
        if rate_mbit is not None and not (rate_mbit > 0 and np.isfinite(rate_mbit)):
            raise ValueError(f"rate_mbit must be a positive number or None, got {rate_mbit!r}")
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {loss!r}")
        for name, p in (("duplicate", duplicate), ("reorder", reorder)):
            if not 0.0 <= p < 1.0:
                raise ValueError(f"{name} must be in [0, 1), got {p!r}")
        self.rate_mbit = rate_mbit
        self.loss = float(loss)
        self.duplicate = float(duplicate)
        self.reorder = float(reorder)
        self.realtime = realtime
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.seconds = 0.0  # simulated transmission time of every attempt, lost ones included
        self.attempts = 0
        self.dropped = 0
        self.bytes_attempted = 0
        self.duplicated = 0  # messages put twice
        self.reordered = 0  # messages held back behind the next one
        self._held: list = []  # what a reorder holds back, put after the next delivered message

    def transmit(self, nbytes: int) -> tuple[bool, float]:
        """One send attempt of `nbytes`: (delivered, simulated seconds). A lost message still costs its time."""
        if nbytes < 0:
            raise ValueError(f"nbytes must be >= 0, got {nbytes}")
        seconds = 0.0 if self.rate_mbit is None else nbytes * 8 / (self.rate_mbit * 1e6)
        with self._lock:
            delivered = not (self.loss > 0 and self._rng.random() < self.loss)
            self.attempts += 1
            self.dropped += 0 if delivered else 1
            self.seconds += seconds
            self.bytes_attempted += nbytes
        if self.realtime and seconds > 0:
            time.sleep(seconds)
        return delivered, seconds

    def route(self, item, nbytes: int) -> list:
        """One send attempt of `item` (`nbytes` long) through the faults: the items to put now, in order.

        [] when it is lost or held back; [item, item] when duplicated; a message held back earlier
        comes right after this one. Loss is decided by `transmit` (time and counts included).
        """
        delivered, _ = self.transmit(nbytes)
        with self._lock:
            if not delivered:
                return []
            out = [item]
            if self.duplicate > 0 and self._rng.random() < self.duplicate:
                out.append(item)
                self.duplicated += 1
            if self._held:
                out, self._held = out + self._held, []
            elif self.reorder > 0 and self._rng.random() < self.reorder:
                self._held = out
                self.reordered += 1
                return []
            return out

    def flush(self) -> list:
        """What is still held back (the sender puts it when it closes, so a reorder never becomes a loss)."""
        with self._lock:
            out, self._held = self._held, []
            return out

    def as_dict(self) -> dict:
        with self._lock:
            return {
                "rate_mbit": self.rate_mbit,
                "loss": self.loss,
                "duplicate": self.duplicate,
                "reorder": self.reorder,
                "duplicated": self.duplicated,
                "reordered": self.reordered,
                "seconds": self.seconds,
                "attempts": self.attempts,
                "dropped": self.dropped,
                "bytes_attempted": self.bytes_attempted,
            }
