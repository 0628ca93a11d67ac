"""GaussianModel: raw, unconstrained parameters and their activations (SH degree 0).

Raw parameters (what the optimiser sees and what goes on the wire, Inria 3DGS layout):
    means          [N, 3]  world (submap) coordinates, metres
    quats          [N, 4]  wxyz, unnormalised (the rasterizer normalises)
    log_scales     [N, 3]  scale = exp(log_scales)
    opacity_logits [N]     opacity = sigmoid(opacity_logits)
    f_dc           [N, 3]  SH degree-0 coefficient; colour = 0.5 + SH_C0 * f_dc (not view-dependent)
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

SH_C0 = 0.28209479177387814  # Y_0^0 = 1 / (2 sqrt(pi))
PARAM_NAMES = ("means", "quats", "log_scales", "opacity_logits", "f_dc")
_PARAM_WIDTH = {"means": 3, "quats": 4, "log_scales": 3, "opacity_logits": None, "f_dc": 3}


def rgb_to_sh(rgb: torch.Tensor) -> torch.Tensor:
    return (rgb - 0.5) / SH_C0


def sh_to_rgb(f_dc: torch.Tensor) -> torch.Tensor:
    return 0.5 + SH_C0 * f_dc


@dataclass(frozen=True)
class LearningRates:
    means: float
    quats: float
    log_scales: float
    opacity_logits: float
    f_dc: float


def fused_adam(groups: list[dict], device: torch.device) -> torch.optim.Adam:
    """Adam (eps 1e-15) over parameter groups on `device`: torch's fused kernel on CPU and CUDA, one
    call over all tensors per step instead of the per-tensor loop (the same update up to float
    rounding), the default implementation elsewhere."""
    return torch.optim.Adam(groups, eps=1e-15, fused=True if torch.device(device).type in ("cpu", "cuda") else None)


class GaussianModel:
    """A set of Gaussians with optional Adam state that add/remove keep aligned row by row."""

    def __init__(self, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu") -> None:
        self.dtype = dtype
        self.device = torch.device(device)
        self.params: dict[str, torch.nn.Parameter] = {
            name: torch.nn.Parameter(torch.zeros((0, w) if w else (0,), dtype=dtype, device=self.device))
            for name, w in _PARAM_WIDTH.items()
        }
        self.optimizer: torch.optim.Adam | None = None

    # ----- construction -----------------------------------------------------------------------
    @classmethod
    def from_raw(cls, raw: dict[str, torch.Tensor]) -> "GaussianModel":
        """A model holding copies of raw parameter tensors (e.g. decoded from the wire)."""
        missing = set(PARAM_NAMES) - set(raw)
        if missing:
            raise ValueError(f"raw Gaussian parameters lack {sorted(missing)}")
        first = raw["means"]
        model = cls(dtype=first.dtype, device=first.device)
        n = first.shape[0]
        for name, w in _PARAM_WIDTH.items():
            t = raw[name]
            expected = (n, w) if w else (n,)
            if tuple(t.shape) != expected:
                raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {expected}")
            model.params[name] = torch.nn.Parameter(t.detach().clone().to(model.dtype))
        return model

    def __len__(self) -> int:
        return self.params["means"].shape[0]

    # ----- activations ------------------------------------------------------------------------
    @property
    def means(self) -> torch.Tensor:  # [N, 3]
        return self.params["means"]

    @property
    def quats(self) -> torch.Tensor:  # [N, 4]
        return self.params["quats"]

    @property
    def scales(self) -> torch.Tensor:  # [N, 3]
        return torch.exp(self.params["log_scales"])

    @property
    def opacities(self) -> torch.Tensor:  # [N]
        return torch.sigmoid(self.params["opacity_logits"])

    @property
    def colors(self) -> torch.Tensor:  # [N, 3]
        return sh_to_rgb(self.params["f_dc"])

    def raw(self) -> dict[str, torch.Tensor]:
        """Detached copies of the raw parameters."""
        return {name: p.detach().clone() for name, p in self.params.items()}

    # ----- optimiser --------------------------------------------------------------------------
    def make_optimizer(self, lr: LearningRates) -> torch.optim.Adam:
        """A fresh Adam over all parameters, one group per parameter (named, so edits find them).

        On CPU and CUDA it is torch's fused Adam: one kernel over all tensors per step instead of
        the per-tensor loop, the same update up to float rounding and faster (the Adam step row of
        benchmarks/bm_mapping_step.py).
        """
        groups = [{"params": [self.params[n]], "lr": getattr(lr, n), "name": n} for n in PARAM_NAMES]
        self.optimizer = fused_adam(groups, self.device)
        return self.optimizer

    def set_requires_grad(self, flag: bool) -> None:
        for p in self.params.values():
            p.requires_grad_(flag)

    # ----- edits that keep the optimiser in sync ------------------------------------------------
    def add(self, means: torch.Tensor, colors: torch.Tensor, scales: torch.Tensor, opacity: float) -> None:
        """Append Gaussians: isotropic or anisotropic `scales` [M, 3] (linear), identity rotation.

        New rows start with zero Adam moments; existing rows keep theirs.
        """
        m = means.shape[0]
        if m == 0:
            return
        new = {
            "means": means.to(self.device, self.dtype),
            "quats": torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=self.dtype, device=self.device).repeat(m, 1),
            "log_scales": torch.log(scales.to(self.device, self.dtype).clamp_min(1e-8)),
            "opacity_logits": torch.full((m,), float(torch.logit(torch.tensor(opacity))), dtype=self.dtype, device=self.device),
            "f_dc": rgb_to_sh(colors.to(self.device, self.dtype)),
        }
        self._replace(lambda name, old: torch.cat([old, new[name]], 0), lambda name, s: torch.cat([s, torch.zeros_like(new[name])], 0))

    def remove(self, keep: torch.Tensor) -> None:
        """Keep only rows where `keep` [N] bool is True, in parameters and Adam moments alike."""
        if keep.dtype != torch.bool or keep.shape != (len(self),):
            raise ValueError(f"keep must be a bool mask of shape ({len(self)},), got {keep.dtype} {tuple(keep.shape)}")
        keep = keep.to(self.device)
        self._replace(lambda name, old: old[keep], lambda name, s: s[keep])

    def _replace(self, new_param, new_state) -> None:
        for name in PARAM_NAMES:
            old = self.params[name]
            param = torch.nn.Parameter(new_param(name, old.detach()), requires_grad=old.requires_grad)
            if self.optimizer is not None:
                group = next(g for g in self.optimizer.param_groups if g.get("name") == name)
                state = self.optimizer.state.pop(old, None)
                group["params"][0] = param
                if state:
                    state["exp_avg"] = new_state(name, state["exp_avg"])
                    state["exp_avg_sq"] = new_state(name, state["exp_avg_sq"])
                    self.optimizer.state[param] = state
            self.params[name] = param
