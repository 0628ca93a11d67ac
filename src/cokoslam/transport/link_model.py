"""A simulated link (rate limit and message loss) applied on the agent side (DESIGN §6).

The model answers "how long would this message take on a link of R Mbit/s, and was it lost?".
It does not sleep by default: runs stay fast and the simulated time is reported next to the bytes,
so a bandwidth budget can be evaluated on loopback. A lost message is not put on the wire; the
agent's resend-after-timeout then recovers it, exactly as it would recover a real loss.
"""

from __future__ import annotations

import threading
import time

import numpy as np


class LinkModel:
    """Rate limit (`rate_mbit`, None = unlimited) and i.i.d. message loss with a seeded RNG.

    `realtime=True` makes `transmit` sleep for the simulated time (for demos); the default only reports it.
    Thread-safe: an agent link transmits from its caller thread and from its resend thread.
    """

    def __init__(self, rate_mbit: float | None = None, loss: float = 0.0, seed: int = 0, realtime: bool = False) -> None:
        if rate_mbit is not None and not (rate_mbit > 0 and np.isfinite(rate_mbit)):
            raise ValueError(f"rate_mbit must be a positive number or None, got {rate_mbit!r}")
        if not 0.0 <= loss < 1.0:
            raise ValueError(f"loss must be in [0, 1), got {loss!r}")
        self.rate_mbit = rate_mbit
        self.loss = float(loss)
        self.realtime = realtime
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self.seconds = 0.0  # simulated transmission time of every attempt, lost ones included
        self.attempts = 0
        self.dropped = 0
        self.bytes_attempted = 0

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

    def as_dict(self) -> dict:
        with self._lock:
            return {
                "rate_mbit": self.rate_mbit,
                "loss": self.loss,
                "seconds": self.seconds,
                "attempts": self.attempts,
                "dropped": self.dropped,
                "bytes_attempted": self.bytes_attempted,
            }
