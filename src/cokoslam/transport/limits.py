"""The wire decoder's one error type and the caps it checks before allocating anything."""

from __future__ import annotations

from dataclasses import dataclass

from cokoslam.errors import TransportError


class WireError(TransportError):
    """A message was rejected; `reason` is a short code (for counting rejections by reason)."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


@dataclass(frozen=True)
class WireLimits:
    """Caps checked before allocation. Defaults fit the largest reference scenes with headroom."""

    max_message_bytes: int = 256 * 1024 * 1024
    max_header_bytes: int = 64 * 1024
    max_gaussians: int = 4_000_000
    max_keyframes: int = 4096
    max_feature_dim: int = 4096
    max_image_pixels: int = 4096 * 4096
    max_points: int = 4_000_000
    max_submaps: int = 1_000_000
    max_id: int = 2**31 - 1


def require(cond: bool, reason: str, detail: str) -> None:
    """Raise WireError(reason, detail) unless `cond`."""
    if not cond:
        raise WireError(reason, detail)
