"""Measures the paper reports (ALGORITHM.md section 5), off the timed path.

Score maps: per sample and frame, the quality-weighted score of the
informative (core) layers, ``V(f, j)`` of section 3: what the core selection
ranks. Overlap of two normalised spatial distributions: ``sum_i min(P_i, Q_i)``
(1 = identical, 0 = disjoint).

* cross-step overlap: between the maps of consecutive denoising steps, per
  sample and frame (needs a chunk profiled at every step: ``profile`` mode);
* cross-frame overlap: between the maps of adjacent frames f and f+1 of the
  same step, averaged over steps (undefined for F = 1: NaN).
"""

from __future__ import annotations

import math

import torch

from .. import ops, reference

__all__ = ["core_score_maps", "normalise", "overlap", "cross_step_overlap", "cross_frame_overlap"]


def core_score_maps(scores: torch.Tensor, informative_layers: int) -> torch.Tensor:
    """V (B, F, Ns) float64 from scores (B, L, F, Ns).

    ``V = sum_{l in L_core} Q_l S_l / sum Q_l`` over the ``informative_layers``
    layers of largest quality (ties: lower layer); the plain mean over them
    if their qualities sum to 0. Negative or non-finite scores count as 0.
    """
    s = reference.sanitised_scores(scores)
    _, _, q = ops.layer_quality(scores)
    q = q.double()
    maps = []
    for b in range(s.shape[0]):
        layers = reference.topk_indices(q[b], min(informative_layers, s.shape[1]))
        w = q[b, layers]
        total = w.sum()
        sel = s[b, layers]
        maps.append((w[:, None, None] * sel).sum(0) / total if total > 0 else sel.mean(0))
    return torch.stack(maps)


def normalise(maps: torch.Tensor) -> torch.Tensor:
    """Each map (last dim) divided by its sum; a map with zero mass stays 0."""
    mass = maps.sum(dim=-1, keepdim=True)
    return torch.where(mass > 0, maps / mass.clamp_min(1e-300), torch.zeros_like(maps))


def overlap(p: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``sum_i min(P_i, Q_i)`` over the last dim of two normalised distributions."""
    return torch.minimum(p, q).sum(dim=-1)


def cross_step_overlap(step_scores: list, informative_layers: int) -> float:
    """Mean overlap of consecutive steps' maps (per sample and frame); NaN for < 2 steps."""
    if len(step_scores) < 2:
        return math.nan
    maps = [normalise(core_score_maps(s, informative_layers)) for s in step_scores]
    return float(torch.stack([overlap(a, b) for a, b in zip(maps, maps[1:])]).mean())


def cross_frame_overlap(step_scores: list, informative_layers: int) -> float:
    """Mean overlap of adjacent frames' maps, over samples and steps; NaN for F = 1."""
    values = []
    for s in step_scores:
        m = normalise(core_score_maps(s, informative_layers))
        if m.shape[1] > 1:
            values.append(overlap(m[:, :-1], m[:, 1:]).flatten())
    return float(torch.cat(values).mean()) if values else math.nan
