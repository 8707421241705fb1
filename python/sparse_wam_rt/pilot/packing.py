"""Packing: the index maps of one selection (ALGORITHM.md section 4).

A :class:`PackPlan` describes one selection (``select_tokens``' output):
its index maps are computed from it when first asked for. A sparse step
builds its own plan inside its function, at every call, so that with CUDA
graphs the maps are scratch of the graph's pool, not tensors kept beside the
dense baseline's state through the chunk. The maps are

* ``future_index`` (B, F*K): which rows of the future segment are kept,
  ``f * Ns + j`` for every kept position j of frame f (frame-major, ascending
  within a frame, so the packed future segment is itself frame-major);
* per-span sequence indices for the context's per-token tensors (rotary
  tables, position ids, per-token flags): :func:`pack_context` gathers them
  into the packed :class:`TokenContext` that every layer of a sparse step
  reads. A sparse step gathers them itself, from the full context, so that a
  recorded graph keeps no packed copy of the context next to the full one.

Guidance branches share the conditional branch's selection: their rows use
the same indices. Everything is index arithmetic on the device: no host
synchronisation, static shapes.
"""

from __future__ import annotations

import torch

from .. import ops
from ..adapters.base import TokenContext, TokenTensor
from ..adapters.layout import TokenLayout

__all__ = ["PackPlan", "check_context", "pack_context"]


def check_context(ctx: TokenContext, layout: TokenLayout, what: str = "context") -> None:
    """Checks a context's per-token tensors against the layout (metadata only)."""
    if not isinstance(ctx, TokenContext):
        raise TypeError(f"{what} must be a TokenContext, got {type(ctx).__name__}")
    for name, tt in ctx.tokens.items():
        if not isinstance(tt, TokenTensor):
            raise TypeError(f"{what}.tokens[{name!r}] must be a TokenTensor, got {type(tt).__name__}")
        layout.check_span(tuple(tt.span), f"{what}.tokens[{name!r}]")
        t = tt.data
        n = layout.span_length(tuple(tt.span))
        if t.dim() < 2 or t.shape[1] != n:
            raise ValueError(f"{what}.tokens[{name!r}] must have its token axis at dim 1 with {n} tokens "
                             f"(segments {tuple(tt.span)} of layout {layout.describe()}), got shape {tuple(t.shape)}")
        if t.shape[0] not in (1, ctx.batch):
            raise ValueError(f"{what}.tokens[{name!r}] batch must be 1 or {ctx.batch}, got {t.shape[0]}")
        if not t.is_floating_point():
            raise TypeError(f"{what}.tokens[{name!r}] must be floating (encode masks as 0/1 floats), got {t.dtype}")


class PackPlan:
    """Index maps of one selection.

    Args:
        layout: the full (dense) layout.
        selection: int64 (B, F, K) kept positions per frame, ascending
            (``ops.select_tokens``).
        branches: forward rows per sample (2 with guidance): the context has
            ``B * branches`` rows, conditional ones first.

    Attributes:
        packed_layout: the layout of the packed sequence (K tokens per frame).
        selection: the selection it was built from (not copied).
        future_index: int64 (B, F*K), kept rows of the future segment.
        row_future_index: int64 (B*branches, F*K), the same for every row.

    Building a plan makes no tensor: each index map is computed at its first
    use and kept by the plan from then on.
    """

    def __init__(self, layout: TokenLayout, selection: torch.Tensor, branches: int = 1):
        if selection.dim() != 3:
            raise ValueError(f"selection must be (B, F, K), got shape {tuple(selection.shape)}")
        B, F, K = selection.shape
        if F != layout.future_frames:
            raise ValueError(f"selection has {F} frames, layout has F = {layout.future_frames}")
        self.layout = layout
        self.selection = selection
        self.branches = branches
        self._future_index: torch.Tensor | None = None
        self._row_future_index: torch.Tensor | None = None
        self._span_index: dict[tuple[tuple[str, ...], int], torch.Tensor] = {}  # (span, rows) -> index

    @property
    def packed_layout(self) -> TokenLayout:
        """The layout of the packed sequence (K tokens per frame)."""
        return self.layout.with_tokens_per_frame(self.selection.shape[-1])

    @property
    def batch(self) -> int:
        """B, samples (not branch rows)."""
        return self.selection.shape[0]

    @property
    def rows(self) -> int:
        """B * branches, the forward's rows."""
        return self.selection.shape[0] * self.branches

    @property
    def future_index(self) -> torch.Tensor:
        """int64 (B, F*K): ``f * Ns + j`` for every kept position j of frame f."""
        if self._future_index is None:
            B, F, K = self.selection.shape
            offsets = torch.arange(F, device=self.selection.device, dtype=torch.int64)[:, None]
            offsets = offsets * self.layout.tokens_per_frame
            self._future_index = (self.selection.to(torch.int64) + offsets).reshape(B, F * K)
        return self._future_index

    @property
    def row_future_index(self) -> torch.Tensor:
        """int64 (B*branches, F*K): :attr:`future_index` for every forward row."""
        if self._row_future_index is None:
            index = self.future_index
            self._row_future_index = index if self.branches == 1 else index.repeat(self.branches, 1)
        return self._row_future_index

    def span_index(self, span: tuple[str, ...]) -> torch.Tensor:
        """int64 (B*branches, packed span length): rows of a per-token tensor covering ``span``."""
        return self._span_index_for(tuple(span), self.row_future_index)

    def _span_index_for(self, span: tuple[str, ...], future: torch.Tensor) -> torch.Tensor:
        """The span index with ``future`` (R, F*K) as the future segment's rows: R rows."""
        key = (span, future.shape[0])
        if key not in self._span_index:
            parts, offset = [], 0
            for name in span:
                seg = self.layout.segment(name)
                if seg.role == "future":
                    parts.append(future + offset)
                else:
                    idx = torch.arange(offset, offset + seg.length, device=self.selection.device)
                    parts.append(idx.expand(future.shape[0], -1))
                offset += seg.length
            self._span_index[key] = torch.cat(parts, dim=1)
        return self._span_index[key]

    def check_rows(self, rows: int, what: str = "context") -> None:
        """Raises unless ``rows`` (a context's batch) is the plan's B * branches."""
        if rows != self.rows:
            raise ValueError(f"{what} has {rows} rows, the plan expects B * branches = {self.rows}")

    def context_indices(self, ctx: TokenContext) -> list[torch.Tensor]:
        """int64 sequence indices of the context's per-token tensors that cover
        the future segment, in ``ctx.tokens`` order (what :func:`pack_context`
        takes): (B*branches, packed span length) each, or (1, ...) for a table
        shared by every row when there is one sample (every row then keeps
        the same positions)."""
        self.check_rows(ctx.batch)
        fut = self.layout.future.name
        indices = []
        for tt in ctx.tokens.values():
            if fut in tt.span:
                # One sample: every row keeps the same positions, so a shared
                # table needs the one row, made from future_index (no repeat).
                shared = tt.data.shape[0] == 1 and self.batch == 1
                indices.append(self._span_index_for(tuple(tt.span),
                                                    self.future_index if shared else self.row_future_index))
        return indices

    def pack_context(self, ctx: TokenContext) -> TokenContext:
        """The packed context of this selection (see :func:`pack_context`)."""
        return pack_context(ctx, self.layout.future.name, self.context_indices(ctx))

    def kept_mask(self) -> torch.Tensor:
        """bool (B, F*Ns): the retained-position mask M."""
        mask = torch.zeros(self.batch, self.layout.future.length, dtype=torch.bool, device=self.future_index.device)
        return mask.scatter_(1, self.future_index, True)


def pack_context(ctx: TokenContext, future: str, indices) -> TokenContext:
    """The context of the packed sequence.

    Args:
        ctx: the full context.
        future: the name of the future segment.
        indices: :meth:`PackPlan.context_indices` of ``ctx``, one index per
            per-token tensor whose span covers ``future``.

    Returns:
        ``ctx`` with each of those tensors gathered at its index (a table of
        batch 1 is read by every row of an index with several rows); the
        other tensors and the extras as they are. Only views and
        ``pack_tokens``: a sparse step calls this inside its traced function,
        so the packed tables are a graph's scratch, not buffers it keeps.
    """
    tokens, rest = {}, iter(indices)
    for name, tt in ctx.tokens.items():
        if future not in tt.span:
            tokens[name] = tt
            continue
        index = next(rest, None)
        if index is None:
            raise ValueError(f"pack_context: no index for context tensor {name!r} (got {len(indices)} indices)")
        data = tt.data if tt.data.shape[0] == index.shape[0] else tt.data.expand(index.shape[0], *tt.data.shape[1:])
        flat = data.reshape(data.shape[0], data.shape[1], -1)
        packed = ops.pack_tokens(flat, index, check_index=False)
        tokens[name] = TokenTensor(packed.reshape(data.shape[0], packed.shape[1], *data.shape[2:]), tt.span)
    if next(rest, None) is not None:
        raise ValueError(f"pack_context: {len(indices)} indices for fewer context tensors over {future!r}")
    return TokenContext(tokens=tokens, extras=ctx.extras, batch=ctx.batch)
