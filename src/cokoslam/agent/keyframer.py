"""Keyframe and new-submap decisions (paper §3.1, DESIGN §4).

Feature mode (the paper): a frame is a keyframe when its feature distance to *every* keyframe of
the current submap is at least alpha. Descriptors are unit vectors, so the Euclidean distance
|a - b| = sqrt(2 - 2 cos) is monotone in the cosine distance 1 - cos; we threshold the cosine
distance (alpha = 0.02 in the reference code; calibrated per descriptor, see docs/descriptors.md).
A new submap starts when the frame is far enough from the submap's first frame (cosine distance >
new_submap_threshold) and the submap holds at least `min_keyframes` keyframes, or unconditionally
when it holds `max_keyframes` (the upper bound the reference lacks).

Baseline mode (MAGiC-SLAM): a keyframe every n-th frame, a new submap every m frames.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

Decision = Literal["skip", "keyframe", "new_submap"]


@dataclass
class KeyframeDecision:
    decision: Decision
    distance_to_keyframes: float  # min cosine distance to the submap's keyframes (nan in baseline mode)
    distance_to_anchor: float  # cosine distance to the submap's first keyframe


class Keyframer:
    def __init__(
        self,
        mode: Literal["feature", "every_n"],
        threshold: float,
        new_submap_threshold: float,
        min_keyframes: int,
        max_keyframes: int,
        every_n: int,
        new_submap_every: int,
    ) -> None:
        if mode not in ("feature", "every_n"):
            raise ValueError(f"keyframing mode must be feature or every_n, got {mode!r}")
        if max_keyframes < min_keyframes or min_keyframes < 1:
            raise ValueError("need 1 <= min_keyframes <= max_keyframes")
        self.mode = mode
        self.threshold = threshold
        self.new_submap_threshold = new_submap_threshold
        self.min_keyframes = min_keyframes
        self.max_keyframes = max_keyframes
        self.every_n = every_n
        self.new_submap_every = new_submap_every
        self._features: list[np.ndarray] = []  # keyframe features of the current submap (feature mode)
        self._n_keyframes = 0  # keyframes of the current submap
        self._submap_start_frame: int | None = None

    @property
    def n_keyframes(self) -> int:
        return self._n_keyframes

    def decide(self, frame_index: int, feature: np.ndarray | None) -> KeyframeDecision:
        """Classify a frame. The first frame ever starts the first submap."""
        if self._submap_start_frame is None:
            return KeyframeDecision("new_submap", float("nan"), float("nan"))
        if self.mode == "every_n":
            since = frame_index - self._submap_start_frame
            if since >= self.new_submap_every or self.n_keyframes >= self.max_keyframes:
                return KeyframeDecision("new_submap", float("nan"), float("nan"))
            return KeyframeDecision("keyframe" if since % self.every_n == 0 else "skip", float("nan"), float("nan"))
        if feature is None:
            raise ValueError("feature keyframing needs a descriptor for every frame")
        feats = np.stack(self._features)  # [K, D]
        cos = feats @ feature
        d_kf = float(1.0 - cos.max())
        d_anchor = float(1.0 - cos[0])
        if self.n_keyframes >= self.max_keyframes:
            return KeyframeDecision("new_submap", d_kf, d_anchor)
        if d_anchor > self.new_submap_threshold and self.n_keyframes >= self.min_keyframes:
            return KeyframeDecision("new_submap", d_kf, d_anchor)
        return KeyframeDecision("keyframe" if d_kf >= self.threshold else "skip", d_kf, d_anchor)

    def accept(self, frame_index: int, feature: np.ndarray | None, decision: Decision) -> None:
        """Record the decision that the agent acted on (a new submap resets the keyframe set)."""
        if decision == "new_submap":
            self._features = []
            self._n_keyframes = 0
            self._submap_start_frame = frame_index
        if decision in ("new_submap", "keyframe"):
            self._n_keyframes += 1
            if feature is not None:
                self._features.append(np.asarray(feature, dtype=np.float64))
