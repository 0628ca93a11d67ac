"""Loop candidates between submaps from keyframe descriptors (paper §3.3, DESIGN §5).

Percentile rule (the paper): for keyframe k of submap S, s_self(k) is the p-th percentile of its
cosine similarities to the *other* keyframes of S, and s_cross(k) the p-th percentile of its
similarities to the keyframes of submap T. The pair (S, T) is a loop candidate when
s_cross(k) > s_self(k) for at least one keyframe k: T looks at least as much like k as k's own
submap does. Candidates are ranked by the largest margin s_cross - s_self.

Nearest rule (the authors' code): one descriptor per submap (its first keyframe), a candidate when
the cosine similarity exceeds a threshold.

Immediately adjacent submaps of the same agent are skipped: odometry links them already.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np


@dataclass(frozen=True)
class SubmapDescriptors:
    agent_id: int
    submap_id: int
    features: np.ndarray  # [K, D] unit rows


@dataclass(frozen=True)
class LoopCandidate:
    source: tuple[int, int]  # (agent, submap) of the new submap
    target: tuple[int, int]
    score: float  # what candidates are ranked by: the max margin or the best keyframe-pair cosine (percentile rule); the cosine (nearest rule)
    votes: int  # keyframes of the source for which the rule fired


def percentile_margins(S: np.ndarray, T: np.ndarray, p: float) -> np.ndarray:
    """[K_S] margins s_cross(k) - s_self(k); NaN for every k when S has a single keyframe."""
    return _margins(S @ S.T, S @ T.T, p)


def _margins(self_sim: np.ndarray, cross: np.ndarray, p: float) -> np.ndarray:
    """percentile_margins from S's self-similarities [K_S, K_S] and its cross-similarities [K_S, K_T]."""
    n = len(self_sim)
    if n < 2:
        return np.full(n, np.nan)
    off = ~np.eye(n, dtype=bool)
    s_self = np.percentile(self_sim[off].reshape(n, n - 1), p, axis=1)
    return np.percentile(cross, p, axis=1) - s_self


def adjacent(a: SubmapDescriptors, b: SubmapDescriptors) -> bool:
    return a.agent_id == b.agent_id and abs(a.submap_id - b.submap_id) <= 1


def detect_loops(
    new: SubmapDescriptors,
    stored: list[SubmapDescriptors],
    rule: Literal["percentile", "nearest"] = "percentile",
    percentile: float = 50.0,
    nearest_min_cos: float = 0.95,
    skip_adjacent: bool = True,
    max_candidates: int = 3,
    rank: Literal["margin", "similarity"] = "similarity",
) -> list[LoopCandidate]:
    """Candidates for `new` against every stored submap, best first.

    Percentile-rule candidates are ranked by `rank`: the largest margin, or the cosine of the most
    similar keyframe pair. Why the latter by default: on the 3-agent demo, the one true overlap of
    agent 2 (two views 12 cm apart, cosine 0.996) had a smaller margin than three wrong pairs and
    was cut by max_candidates; a near-duplicate view pair is the better evidence of overlap."""
    out = []
    new_self = new.features @ new.features.T
    for other in stored:
        if (other.agent_id, other.submap_id) == (new.agent_id, new.submap_id):
            continue
        if skip_adjacent and adjacent(new, other):
            continue
        if rule == "nearest":
            cos = float(new.features[0] @ other.features[0])
            if cos > nearest_min_cos:
                out.append(LoopCandidate((new.agent_id, new.submap_id), (other.agent_id, other.submap_id), cos, 1))
            continue
        # Both directions: a submap with a single keyframe has no s_self, the other side may.
        cross = new.features @ other.features.T  # computed once, read in both directions
        m1 = _margins(new_self, cross, percentile)
        m2 = _margins(other.features @ other.features.T, cross.T, percentile)
        margins = np.concatenate([m1[np.isfinite(m1)], m2[np.isfinite(m2)]])
        votes = int((margins > 0).sum())
        if votes:
            score = float(margins.max()) if rank == "margin" else float(cross.max())
            out.append(LoopCandidate((new.agent_id, new.submap_id), (other.agent_id, other.submap_id), score, votes))
    out.sort(key=lambda c: -c.score)
    return out[:max_candidates]
