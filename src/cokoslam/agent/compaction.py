"""GaussianSPA compaction (paper §3.2, Algorithm 1): ADMM optimisation-sparsification on opacities.

Within a window of a mapping call (by default 70 % to 95 % of its iterations):
  * the loss gets the penalty  delta/2 * ||a - z + lam||^2  (a = opacities, differentiable);
  * after each optimiser step:  z = prox(a + lam)  (keep the kappa fraction of largest entries,
    zero the rest), then  lam += a - z;
  * the window ends early when ||a - z||^2 <= epsilon;
and at the window's end the Gaussians whose z is zero are removed.

`prox_keep_top` and `update_multiplier` are the two maths steps, unit-tested on hand-checked cases
(and `prox_keep_top` against its sorting twin on random values with ties).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


def keep_count(n: int, kappa: float) -> int:
    """How many of n Gaussians the sparsity constraint keeps: n - floor((1 - kappa) n).

    For small n the number removed rounds down to zero, so nothing is removed (the authors' code
    zeroed *everything* when n < 20).
    """
    if n <= 0:
        return 0
    return n - math.floor((1.0 - kappa) * n + 1e-9)


def prox_keep_top(v: torch.Tensor, k: int) -> torch.Tensor:
    """Proximal operator of the indicator of {||z||_0 <= k}: keep the k largest entries of v, zero the rest.

    Ties at the threshold are broken by index (stable), so exactly k entries survive.
    """
    n = v.shape[0]
    if k >= n:
        return v.clone()
    z = torch.zeros_like(v)
    if k <= 0:
        return z
    # The k-th largest value by selection, O(n) instead of a full sort at every compaction step:
    # every entry above it is kept, and of those equal to it the first ones by index that make k,
    # the same set as a stable descending sort (prox_keep_top_sorted, the tests' twin).
    threshold = torch.kthvalue(v, n - k + 1).values
    above = v > threshold
    tied = v == threshold
    keep = above | (tied & (torch.cumsum(tied, 0) <= k - int(above.sum())))
    z[keep] = v[keep]
    return z


def prox_keep_top_sorted(v: torch.Tensor, k: int) -> torch.Tensor:
    """The reference twin of prox_keep_top: a stable sort of the negated values (ties keep index order)."""
    z = torch.zeros_like(v)
    order = torch.sort(-v, stable=True).indices[: max(k, 0)]
    z[order] = v[order]
    return z


def update_multiplier(lam: torch.Tensor, a: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """Scaled dual ascent: lam + a - z."""
    return lam + a - z


@dataclass
class CompactionSchedule:
    """Window of one mapping call, in iterations: penalty on for start <= it < end, removal at end."""

    start: int
    end: int

    @classmethod
    def for_iterations(cls, iterations: int, start_frac: float, end_frac: float) -> "CompactionSchedule":
        start = int(start_frac * iterations)
        end = max(start + 1, int(end_frac * iterations))
        return cls(start, min(end, iterations))


class GaussianSPA:
    """ADMM state (z, lam) for one mapping call. Typed scalars in; the factory reads the config."""

    def __init__(self, delta: float, kappa: float, epsilon: float) -> None:
        if not (0 < kappa <= 1) or delta <= 0 or epsilon < 0:
            raise ValueError(f"invalid GaussianSPA parameters delta={delta}, kappa={kappa}, epsilon={epsilon}")
        self.delta, self.kappa, self.epsilon = delta, kappa, epsilon
        self.z: torch.Tensor | None = None  # [N]
        self.lam: torch.Tensor | None = None  # [N]
        self.residual = math.inf
        self.converged = False
        self.k = 0

    @property
    def active(self) -> bool:
        return self.z is not None and not self.converged

    def begin(self, a: torch.Tensor) -> None:
        """Start: z <- a, lam <- 0, and the target count k = kappa * N for this call."""
        a = a.detach()
        self.k = keep_count(a.shape[0], self.kappa)
        self.z = a.clone()
        self.lam = torch.zeros_like(a)
        self.residual = math.inf
        self.converged = False

    def penalty(self, a: torch.Tensor) -> torch.Tensor:
        """delta/2 * ||a - z + lam||^2, to be added to the loss (gradient flows into a)."""
        if not self.active:
            return a.sum() * 0.0
        return 0.5 * self.delta * torch.sum((a - self.z + self.lam) ** 2)

    @torch.no_grad()
    def step(self, a: torch.Tensor) -> float:
        """After an optimiser step: sparsify z, update lam; returns ||a - z||^2 and sets `converged`."""
        if not self.active:
            return self.residual
        a = a.detach()
        self.z = prox_keep_top(a + self.lam, self.k)
        self.lam = update_multiplier(self.lam, a, self.z)
        self.residual = float(torch.sum((a - self.z) ** 2))
        self.converged = self.residual <= self.epsilon
        return self.residual

    def zero_mask(self) -> torch.Tensor:
        """[N] bool: the Gaussians the sparsification zeroed (to remove)."""
        if self.z is None:
            raise RuntimeError("GaussianSPA.zero_mask() before begin()")
        return self.z == 0

    def finish(self) -> None:
        """End the window: no more penalty or updates until the next `begin`."""
        self.z = None
        self.lam = None

    def keep_rows(self, keep: torch.Tensor) -> None:
        """Follow a removal of Gaussians made elsewhere (e.g. opacity pruning) inside the window."""
        if self.z is not None:
            self.z, self.lam = self.z[keep], self.lam[keep]
            self.k = min(self.k, int(keep.sum()))
