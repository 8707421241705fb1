"""The engine's side of an attention site: block-visibility attention.

The layout's visibility is segment-level, so the queries split into a few
*blocks* of consecutive segments that see the same keys (FastWAM:
observation -> observation; future -> observation + future; actions -> all).
Each block runs as one **unmasked** ``scaled_dot_product_attention`` call
over the keys it sees: flash-capable on CUDA, no boolean mask anywhere, and
attention counted over the pairs actually computed. The same code runs the
dense sequence and the packed one (the packed layout only has a shorter
future segment).

The plan depends only on the layout's lengths, so it is built once per
policy and reused across layers, steps and chunks; a call has no
data-dependent control flow (graph-capturable).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..adapters.layout import TokenLayout
from .profiling import ScoreProfiler, attention_with_action_lse

__all__ = ["QueryBlock", "plan_query_blocks", "LayoutAttention", "attention_pairs"]


@dataclass(frozen=True)
class QueryBlock:
    """Consecutive query rows that see the same keys.

    Attributes:
        rows: ``(start, stop)`` query rows in the sequence.
        keys: merged ``(start, stop)`` key ranges they see, ascending.
        action_rows: ``(start, stop)`` of the action queries *within* the
            block, or ``None`` if the block holds no action token.
    """

    rows: tuple[int, int]
    keys: tuple[tuple[int, int], ...]
    action_rows: tuple[int, int] | None

    @property
    def num_keys(self) -> int:
        """Keys each query of the block sees."""
        return sum(b - a for a, b in self.keys)


def _merge(ranges):
    merged = []
    for a, b in sorted(ranges):
        if merged and merged[-1][1] == a:
            merged[-1] = (merged[-1][0], b)
        else:
            merged.append((a, b))
    return tuple(merged)


def plan_query_blocks(layout: TokenLayout) -> tuple[QueryBlock, ...]:
    """Groups adjacent segments with equal visibility into query blocks."""
    groups: list[list] = []
    for seg in layout.segments:
        seen = layout.visible(seg.name)
        if groups and groups[-1][1] == seen:
            groups[-1][0].append(seg.name)
        else:
            groups.append([[seg.name], seen])
    a0, a1 = layout.bounds(layout.action.name)
    blocks = []
    for names, seen in groups:
        start, stop = layout.bounds(names[0])[0], layout.bounds(names[-1])[1]
        keys = _merge(layout.bounds(n) for n in seen)
        action = (a0 - start, a1 - start) if start <= a0 < stop else None
        blocks.append(QueryBlock((start, stop), keys, action))
    return tuple(blocks)


def attention_pairs(layout: TokenLayout) -> int:
    """Query-key pairs one head computes over the layout (for FLOP counts)."""
    return sum((b.rows[1] - b.rows[0]) * b.num_keys for b in plan_query_blocks(layout))


def _take(t: torch.Tensor, ranges) -> torch.Tensor:
    if len(ranges) == 1:
        a, b = ranges[0]
        return t if (a, b) == (0, t.shape[2]) else t[:, :, a:b]
    return torch.cat([t[:, :, a:b] for a, b in ranges], dim=2)


class LayoutAttention:
    """``attention(layer, q, k, v, scale=None) -> out`` under a layout's visibility.

    Args:
        layout: the layout of the sequences this instance will see (full or
            packed).
        scale: the model's softmax scale (a site may pass its own).
        profiler: if given, every call also scores the conditional branch's
            action-to-future attention of that layer (full steps only).

    Call arguments: q (B', Nh, N, d), k and v (B', Nkv, N, d) with N =
    ``layout.total``, tokens in layout order. Returns (B', Nh, N, d) in q's
    dtype.
    """

    def __init__(self, layout: TokenLayout, scale: float, profiler: ScoreProfiler | None = None):
        self.layout = layout
        self.scale = float(scale)
        self.profiler = profiler
        self.blocks = plan_query_blocks(layout)
        self.future = layout.bounds(layout.future.name)

    def with_profiler(self, profiler: ScoreProfiler | None) -> "LayoutAttention":
        """A copy sharing the plan, reporting to ``profiler`` (call it outside
        traced code: dynamo does not trace ``copy.copy``)."""
        twin = copy.copy(self)
        twin.profiler = profiler
        return twin

    def __call__(self, layer: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale=None) -> torch.Tensor:
        n = self.layout.total
        if q.shape[2] != n or k.shape[2] != n or v.shape[2] != n:
            raise ValueError(f"attention site {layer}: q/k/v must have {n} tokens (layout "
                             f"{self.layout.describe()}), got {q.shape[2]}/{k.shape[2]}/{v.shape[2]}")
        if q.shape[1] % k.shape[1]:
            raise ValueError(f"attention site {layer}: query heads {q.shape[1]} must be a multiple of "
                             f"kv heads {k.shape[1]}")
        scale = self.scale if scale is None else float(scale)
        gqa = k.shape[1] != q.shape[1]
        outs = []
        for block in self.blocks:
            r0, r1 = block.rows
            qb = q if (r0, r1) == (0, n) else q[:, :, r0:r1]
            kb, vb = _take(k, block.keys), _take(v, block.keys)
            if self.profiler is not None and block.action_rows is not None:
                p = self.profiler
                out, lse = attention_with_action_lse(qb, kb, vb, scale=scale, action_rows=block.action_rows,
                                                     cond_rows=p.cond_rows)
                a0, a1 = block.action_rows
                f0, f1 = self.future
                p.record(layer, qb[:p.cond_rows, :, a0:a1], k[:p.cond_rows, :, f0:f1], lse, scale)
            else:
                out = F.scaled_dot_product_attention(qb, kb, vb, scale=scale, enable_gqa=gqa)
            outs.append(out)
        return outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)
