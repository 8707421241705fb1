"""The engine's side of an attention site: block-visibility attention.

The layout's visibility is segment-level, so the queries split into a few
*blocks* of consecutive segments that see the same keys (FastWAM:
observation -> observation; future -> observation + future; actions -> all).
Each block runs as one **unmasked** ``scaled_dot_product_attention`` call
over the keys it sees: flash-capable on CUDA, no boolean mask anywhere, and
attention counted over the pairs actually computed. The same code runs the
dense sequence and the packed one (the packed layout only has a shorter
future segment). Key-only segments (see :mod:`~sparse_wam_rt.adapters.layout`)
form no query block: their queries are not run, their keys join the blocks
that see them.

The plan depends only on the layout's lengths, so it is built once per
policy and reused across layers, steps and chunks; a call has no
data-dependent control flow (graph-capturable).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from .. import ops
from ..adapters.base import AttentionSpec
from ..adapters.layout import TokenLayout
from .profiling import ScoreProfiler, attention_with_action_lse

__all__ = ["QueryBlock", "plan_query_blocks", "LayoutAttention", "attention_pairs"]


@dataclass(frozen=True)
class QueryBlock:
    """Consecutive query rows that see the same keys.

    Attributes:
        rows: ``(start, stop)`` query rows, in query coordinates (the
            sequence without its key-only segments).
        keys: merged ``(start, stop)`` key ranges they see, ascending, in
            sequence coordinates.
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
    """Groups adjacent query segments with equal visibility into query blocks
    (key-only segments have none)."""
    groups: list[list] = []
    for seg in layout.segments:
        if seg.key_only:
            continue
        seen = layout.visible(seg.name)
        if groups and groups[-1][1] == seen:
            groups[-1][0].append(seg.name)
        else:
            groups.append([[seg.name], seen])
    a0, a1 = layout.query_bounds(layout.action.name)
    blocks = []
    for names, seen in groups:
        start, stop = layout.query_bounds(names[0])[0], layout.query_bounds(names[-1])[1]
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
        spec: if given, the adapter's declared geometry, which every call is
            checked against (q's heads and head dim, k's and v's heads): the
            engine reads ``num_layers`` and the scale from it, so a spec that
            does not describe the model would otherwise go unnoticed.

    Call arguments: q (B', Nh, Nq, d) with Nq = ``layout.query_total`` (the
    tokens of the segments that are not key-only), k and v (B', Nkv, N, d)
    with N = ``layout.total`` (every segment's, key-only ones included),
    tokens in layout order; Nq = N without key-only segments. Optionally
    ``attn_mask``, the model's own mask at that site (an :class:`~sparse_wam_rt.adapters.SdpaRouter`
    passes it on), which the layout's visibility replaces: it must be
    boolean, and where it can be read (eager, not inside a CUDA-graph capture
    or a compiled step) it must equal ``layout.visibility_mask()`` (Nq, N),
    broadcast over batch and heads; it is read once per shape and device.
    Returns (B', Nh, Nq, d) in q's dtype.
    """

    def __init__(self, layout: TokenLayout, scale: float, profiler: ScoreProfiler | None = None, *,
                 spec: AttentionSpec | None = None):
        self.layout = layout
        self.scale = float(scale)
        self.profiler = profiler
        self.spec = spec
        self.blocks = plan_query_blocks(layout)
        self.future = layout.bounds(layout.future.name)
        self.tokens = (layout.query_total, layout.total)  # (Nq, N), checked at every call
        self._masks_read: set = set()  # (shape, device) of the model masks already compared

    def with_profiler(self, profiler: ScoreProfiler | None) -> "LayoutAttention":
        """A copy sharing the plan, reporting to ``profiler`` (call it outside
        traced code: dynamo does not trace ``copy.copy``)."""
        twin = copy.copy(self)
        twin.profiler = profiler
        return twin

    def _check_geometry(self, layer: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> None:
        s = self.spec
        if not 0 <= layer < s.num_layers:
            raise ValueError(f"attention site {layer}: layer index must be in [0, {s.num_layers}) "
                             f"(AttentionSpec.num_layers = {s.num_layers})")
        if q.shape[1] != s.num_heads or q.shape[-1] != s.head_dim:
            raise ValueError(f"attention site {layer}: q has {q.shape[1]} heads of dim {q.shape[-1]}, the "
                             f"adapter's AttentionSpec says num_heads = {s.num_heads}, head_dim = {s.head_dim}")
        kv_heads = (s.num_kv_heads, s.num_heads)  # a model may repeat its kv heads before the call
        if k.shape[1] not in kv_heads or v.shape[1] != k.shape[1] or k.shape[-1] != s.head_dim:
            raise ValueError(f"attention site {layer}: k/v have {k.shape[1]}/{v.shape[1]} heads (k of dim "
                             f"{k.shape[-1]}), the adapter's AttentionSpec says num_kv_heads = "
                             f"{s.num_kv_heads} (or num_heads = {s.num_heads}, repeated), head_dim = {s.head_dim}")

    def _check_model_mask(self, layer: int, mask: torch.Tensor) -> None:
        nq, n = self.tokens
        if mask.dtype != torch.bool:
            raise ValueError(f"attention site {layer}: the model's attn_mask is {mask.dtype}; only a boolean "
                             "mask can be replaced by the layout's visibility (a float mask may carry a bias "
                             "the engine would drop): pass a boolean mask, or none")
        try:
            fits = tuple(torch.broadcast_shapes(mask.shape, (nq, n))[-2:]) == (nq, n)
        except RuntimeError:
            fits = False
        if not fits:
            raise ValueError(f"attention site {layer}: the model's attn_mask must broadcast to (..., {nq}, {n}) "
                             f"(layout {self.layout.describe()}), got shape {tuple(mask.shape)}")
        # Reading the mask needs the host: not while tracing or capturing (the
        # eager warm-up calls of graphs read it), and once per shape and device.
        if torch.compiler.is_compiling() or (mask.is_cuda and torch.cuda.is_current_stream_capturing()):
            return
        key = (tuple(mask.shape), mask.device)
        if key in self._masks_read:
            return
        expected = self.layout.visibility_mask(mask.device)
        wrong = mask != expected  # (..., nq, n): the mask broadcast against the visibility
        if wrong.dim() > 2:
            wrong = wrong.flatten(0, -3).any(0)
        if bool(wrong.any()):
            i, j = (int(x) for x in wrong.nonzero()[0])
            raise ValueError(f"attention site {layer}: the model's attn_mask differs from the adapter's "
                             f"declared visibility in {int(wrong.sum())} of {nq * n} query-key pairs, first "
                             f"at query {i}, key {j} (the mask says {'hidden' if expected[i, j] else 'visible'}, "
                             f"the layout {self.layout.describe()} says {'visible' if expected[i, j] else 'hidden'}"
                             "): declare the model's visibility in the adapter's TokenLayout")
        self._masks_read.add(key)

    def __call__(self, layer: int, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale=None,
                 attn_mask: torch.Tensor | None = None) -> torch.Tensor:
        nq, n = self.tokens
        if q.shape[2] != nq or k.shape[2] != n or v.shape[2] != n:
            raise ValueError(f"attention site {layer}: q/k/v must have {nq}/{n}/{n} tokens (layout "
                             f"{self.layout.describe()}), got {q.shape[2]}/{k.shape[2]}/{v.shape[2]}")
        if self.spec is not None:
            self._check_geometry(layer, q, k, v)
        if q.shape[1] % k.shape[1]:
            raise ValueError(f"attention site {layer}: query heads {q.shape[1]} must be a multiple of "
                             f"kv heads {k.shape[1]}")
        if attn_mask is not None:
            self._check_model_mask(layer, attn_mask)
        if scale is None:
            scale = self.scale
        else:
            scale = float(scale)
            if self.spec is not None and self.spec.scale is not None \
                    and not math.isclose(scale, self.spec.softmax_scale, rel_tol=1e-6):
                raise ValueError(f"attention site {layer}: the call's softmax scale {scale:.6g} differs from "
                                 f"the adapter's AttentionSpec.scale = {self.spec.softmax_scale:.6g}; the call's "
                                 "is the one the model computes with: make the spec say the same, or leave it None")
        if self.profiler is not None and q.dtype not in ops.FLOAT_DTYPES:  # fail here, naming the site
            raise TypeError(f"attention site {layer}: q is {ops.dtype_name(q.dtype)}, and Pilot's "
                            "scoring and packing kernels take float32, float16 or bfloat16: run the model in "
                            "one of those (say, model.float()) for sparse inference and profiling; dense "
                            "inference takes any")
        gqa = k.shape[1] != q.shape[1]
        outs = []
        for block in self.blocks:
            r0, r1 = block.rows
            qb = q if (r0, r1) == (0, nq) else q[:, :, r0:r1]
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
