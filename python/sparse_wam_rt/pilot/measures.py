"""Measures the paper reports (ALGORITHM.md section 5), off the timed path.

Score maps: per sample and frame, the quality-weighted score of the
informative (core) layers, ``V(f, j)`` of section 3: what the core selection
ranks (``reference.core_score_maps``, float64 throughout). Each map covers a
frame's Ns tokens, all camera views together, and is normalised to sum 1.
Overlap of two normalised spatial distributions: ``sum_i min(P_i, Q_i)``
(1 = identical, 0 = disjoint).

* cross-step overlap: between the maps of consecutive denoising steps, per
  sample and frame (needs a chunk profiled at every step: ``profile`` mode);
* cross-frame overlap: between the maps of adjacent frames f and f+1 of the
  same step, averaged over samples and steps (undefined for F = 1: NaN).

A map with no mass (every score of the frame 0, negative or non-finite) is
no distribution: the pairs it is part of are left out of the means, and a
mean with no pair left is NaN.
"""

from __future__ import annotations

import math

import torch

from ..reference import core_score_maps  # V (B, F, Ns) float64: the map the selection ranks

__all__ = ["core_score_maps", "normalise", "overlap", "cross_step_overlap", "cross_frame_overlap"]


def normalise(maps: torch.Tensor) -> torch.Tensor:
    """Each map (last dim) divided by its sum; a map with zero mass stays 0.

    Args:
        maps: (..., N) finite, non-negative values.
    Returns:
        float64 (..., N), each row summing to 1 or all 0.
    """
    if not isinstance(maps, torch.Tensor) or not maps.is_floating_point():
        raise TypeError(f"maps must be a floating-point tensor, got "
                        f"{maps.dtype if isinstance(maps, torch.Tensor) else type(maps).__name__}")
    m = maps.double()
    if not bool(torch.isfinite(m).all()) or bool((m < 0).any()):
        raise ValueError("maps must be finite and non-negative")
    mass = m.sum(dim=-1, keepdim=True)
    return torch.where(mass > 0, m / torch.where(mass > 0, mass, torch.ones_like(mass)), torch.zeros_like(m))


def overlap(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``sum_i min(P_i, Q_i)`` over the last dim of two normalised
    distributions of the same shape (..., N); result (...)."""
    if not isinstance(p, torch.Tensor) or not isinstance(q, torch.Tensor):
        raise TypeError("overlap: p and q must be tensors")
    if p.shape != q.shape:
        raise ValueError(f"overlap: p and q must have the same shape, got {tuple(p.shape)} and {tuple(q.shape)}")
    return torch.minimum(p, q).sum(dim=-1)


def _mean_over_massive_pairs(pairs) -> float:
    """Mean overlap over the (p, q) map pairs in which both maps have mass."""
    values = []
    for p, q in pairs:
        has_mass = (p.sum(dim=-1) > 0) & (q.sum(dim=-1) > 0)
        values.append(overlap(p, q)[has_mass].flatten())
    values = torch.cat(values) if values else torch.empty(0)
    return float(values.mean()) if values.numel() else math.nan


def _step_maps(step_scores, informative_layers: int) -> list:
    if not isinstance(step_scores, (list, tuple)):
        raise TypeError(f"step_scores must be a list of (B, L, F, Ns) tensors, got {type(step_scores).__name__}")
    shapes = {tuple(s.shape) for s in step_scores}
    if len(shapes) > 1:
        raise ValueError(f"step_scores must all have one shape (B, L, F, Ns), got {sorted(shapes)}")
    return [normalise(core_score_maps(s, informative_layers)) for s in step_scores]


def cross_step_overlap(step_scores: list, informative_layers: int) -> float:
    """Mean overlap of consecutive steps' maps, per sample and frame.

    Args:
        step_scores: one (B, L, F, Ns) scores tensor per step, all one shape.
        informative_layers: K_layer of the maps (``core_score_maps``).
    Returns:
        The mean over steps t, t+1 and (sample, frame) pairs with mass; NaN
        for fewer than 2 steps or no such pair.
    """
    maps = _step_maps(step_scores, informative_layers)
    return _mean_over_massive_pairs(zip(maps, maps[1:]))


def cross_frame_overlap(step_scores: list, informative_layers: int) -> float:
    """Mean overlap of adjacent frames' maps, over samples and steps.

    Args: as :func:`cross_step_overlap`.
    Returns:
        The mean over steps, samples and frame pairs (f, f+1) with mass; NaN
        for F = 1, no steps or no such pair.
    """
    maps = _step_maps(step_scores, informative_layers)
    return _mean_over_massive_pairs((m[:, :-1], m[:, 1:]) for m in maps)
