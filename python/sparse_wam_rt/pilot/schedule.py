"""The denoising schedule: flow-matching sigmas with shift, Euler updates, and
which steps run dense (full) or packed (sparse). ALGORITHM.md section 4.

    t_k     = 1 - k/T                      (k = 0..T)
    sigma_k = s * t_k / (1 + (s - 1) * t_k)
    x_{k+1} = x_k + (sigma_{k+1} - sigma_k) * v_k
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..fields import int_arg, int_field, real_arg, real_field

__all__ = ["SamplerConfig", "flow_matching_sigmas", "euler_update", "StepSchedule"]


@dataclass(frozen=True)
class SamplerConfig:
    """Flow-matching sampler settings.

    Attributes:
        num_steps: T denoising steps.
        shift: s of the sigma schedule (5.0 in every paper config).
        guidance_scale: classifier-free guidance w; 1.0 runs the conditional
            branch only, otherwise ``v = v_u + w * (v_c - v_u)`` with both
            branches batched in one forward.
    """

    num_steps: int = 10
    shift: float = 5.0
    guidance_scale: float = 1.0

    def __post_init__(self):
        # A wrong type raises TypeError, a value out of range ValueError (as SparseConfig's fields).
        object.__setattr__(self, "num_steps", int_field("SamplerConfig", "num_steps", self.num_steps, 1))
        object.__setattr__(self, "shift", real_field("SamplerConfig", "shift", self.shift, 0.0, strict=True))
        object.__setattr__(self, "guidance_scale",
                           real_field("SamplerConfig", "guidance_scale", self.guidance_scale, 0.0))

    @property
    def branches(self) -> int:
        """Forward rows per sample: 2 with guidance, else 1."""
        return 1 if self.guidance_scale == 1.0 else 2


def flow_matching_sigmas(num_steps: int, shift: float, device=None) -> torch.Tensor:
    """sigma_0 = 1 > ... > sigma_T = 0, float32 (T+1,), computed in float64.

    ``num_steps`` T >= 1; ``shift`` s > 0 (finite): ``sigma = s t / (1 + (s - 1) t)``
    at ``t = 1 - k / T``.
    """
    num_steps = int_arg("num_steps", num_steps, 1)
    shift = real_arg("shift", shift, 0.0, strict=True)
    t = 1.0 - torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    sigma = shift * t / (1.0 + (shift - 1.0) * t)
    return sigma.float().to(device)


def euler_update(x: torch.Tensor, v: torch.Tensor, sigma: torch.Tensor, sigma_next: torch.Tensor) -> torch.Tensor:
    """``x + (sigma_next - sigma) * v`` (float32 state; v is cast)."""
    return x + (sigma_next - sigma) * v.to(x.dtype)


@dataclass(frozen=True)
class StepSchedule:
    """Which of T steps are full (dense, profiled, refresh the selection).

    Attributes:
        num_steps: T.
        full_steps: sorted step indices that run dense; contains 0.
    """

    num_steps: int
    full_steps: tuple[int, ...] = (0,)

    def is_full(self, step: int) -> bool:
        """Whether step k runs dense."""
        return step in self.full_steps

    @property
    def sparse_steps(self) -> tuple[int, ...]:
        """The steps that run packed."""
        return tuple(k for k in range(self.num_steps) if k not in self.full_steps)
