"""The token layout of a WAM's joint sequence, as the engine is told it.

A WAM's joint attention runs over one sequence made of *segments*: context
segments (the clean current frame, a text prefix, state tokens: always kept
whole), exactly one future segment (F latent frames of Ns tokens each,
frame-major: token ``f * Ns + j``) and exactly one action segment (H tokens).
The order of the segments is the model's; the engine never assumes one.

Visibility is segment-level: every query token of a segment sees all key
tokens of the segments listed for it. That covers FastWAM-style block masks
(observation tokens see no future frame, video tokens see no action token,
action tokens see everything) and full attention, and it lets the engine run
each block of queries as one unmasked attention call (flash-capable) instead
of a boolean mask.

A context segment may be *key-only*: its tokens are keys and values of every
step, but the model computes them once per chunk (in ``prepare``) instead of
running their queries at every step. That is exact where the segment's
hidden states cannot change within a chunk: it sees only key-only segments
(checked here), and its modulation and conditions are fixed for the chunk
(the adapter's claim; the engine cannot check it). FastWAM's clean first
frame is such a segment. Attention calls then take queries of the other
segments only, in *query coordinates* (the layout order with the key-only
segments left out: :meth:`TokenLayout.query_bounds`), and keys and values of
every segment, in layout order: the model puts the cached keys and values
where their segments are (JointWAM's clean segments lead the sequence, so
ahead of the step's). Exact means the same mathematics, not the same bits:
the cached tokens' matmuls run at another shape, which a GEMM library may
round differently in the last place.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

import torch

__all__ = ["Segment", "TokenLayout", "ROLES"]

#: Segment roles. ``context`` segments are kept whole in sparse steps.
ROLES = ("context", "future", "action")


@dataclass(frozen=True)
class Segment:
    """One contiguous run of the joint sequence.

    Attributes:
        name: unique name within the layout (e.g. ``"obs"``, ``"future"``).
        length: number of tokens (> 0).
        role: ``"context"``, ``"future"`` or ``"action"``.
        key_only: the segment's keys and values are computed once per chunk
            and its queries never run in a step (``"context"`` segments only;
            see the module docstring).
    """

    name: str
    length: int
    role: str = "context"
    key_only: bool = False

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"Segment.name must be a non-empty str, got {self.name!r}")
        if isinstance(self.length, bool) or not isinstance(self.length, int) or self.length < 1:
            raise ValueError(f"Segment {self.name!r}: length must be a positive int, got {self.length!r}")
        if self.role not in ROLES:
            raise ValueError(f"Segment {self.name!r}: role must be one of {ROLES}, got {self.role!r}")
        if not isinstance(self.key_only, bool):
            raise ValueError(f"Segment {self.name!r}: key_only must be a bool, got {self.key_only!r}")
        if self.key_only and self.role != "context":
            raise ValueError(f"Segment {self.name!r}: only a 'context' segment can be key_only "
                             f"(its tokens are never denoised), got role {self.role!r}")


@dataclass(frozen=True)
class TokenLayout:
    """The joint sequence of one forward: segments in order, F, Ns, visibility.

    Args:
        segments: the segments in sequence order. Exactly one has role
            ``"future"`` (length ``future_frames * tokens_per_frame``) and
            exactly one has role ``"action"`` (length H).
        future_frames: F, latent frames in the future segment.
        tokens_per_frame: Ns, tokens per future frame (all camera views).
        visibility: ``{query segment name: names of the key segments it sees}``
            for every segment, or ``None`` for full attention. The action
            segment must see the future segment (Pilot scores that attention).
        frame_grid: optional ``((rows, cols), ...)`` per camera view, the
            spatial arrangement of one frame's Ns tokens (view-major, each view
            row-major); used only to draw heatmaps. Must add up to Ns.

    Raises:
        ValueError: when the layout does not add up (the message names the
            field and gives the expected and the actual value).
    """

    segments: tuple[Segment, ...]
    future_frames: int
    tokens_per_frame: int
    visibility: Mapping[str, tuple[str, ...]] | None = None
    frame_grid: tuple[tuple[int, int], ...] | None = None
    _offsets: dict = field(init=False, repr=False, compare=False)
    _query_offsets: dict = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        segments = tuple(self.segments)
        object.__setattr__(self, "segments", segments)
        for name, value in (("future_frames", self.future_frames), ("tokens_per_frame", self.tokens_per_frame)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TokenLayout.{name} must be a positive int, got {value!r}")
        if not segments or not all(isinstance(s, Segment) for s in segments):
            raise ValueError("TokenLayout.segments must be a non-empty sequence of Segment")
        names = [s.name for s in segments]
        if len(set(names)) != len(names):
            raise ValueError(f"TokenLayout.segments: names must be unique, got {names}")
        for role in ("future", "action"):
            found = [s.name for s in segments if s.role == role]
            if len(found) != 1:
                raise ValueError(f"TokenLayout.segments: expected exactly one {role!r} segment, got {found}")
        fut = self.future
        expected = self.future_frames * self.tokens_per_frame
        if fut.length != expected:
            raise ValueError(
                f"TokenLayout: future segment {fut.name!r} has {fut.length} tokens, expected "
                f"future_frames * tokens_per_frame = {self.future_frames} * {self.tokens_per_frame} = {expected}")
        offsets, start, query_offsets, query_start = {}, 0, {}, 0
        for s in segments:
            offsets[s.name] = (start, start + s.length)
            start += s.length
            if not s.key_only:
                query_offsets[s.name] = (query_start, query_start + s.length)
                query_start += s.length
        object.__setattr__(self, "_offsets", offsets)
        object.__setattr__(self, "_query_offsets", query_offsets)
        if self.visibility is not None:
            vis = {q: tuple(ks) for q, ks in dict(self.visibility).items()}
            missing = [n for n in names if n not in vis]
            unknown = sorted({n for n in vis} - set(names)
                             | {k for ks in vis.values() for k in ks if k not in names})
            if missing:
                raise ValueError(f"TokenLayout.visibility: no entry for segments {missing} (expected one per segment)")
            if unknown:
                raise ValueError(f"TokenLayout.visibility names unknown segments {unknown}; segments are {names}")
            for q, ks in vis.items():
                if not ks:
                    raise ValueError(f"TokenLayout.visibility[{q!r}] is empty: every token must see some key")
            for q in (s.name for s in segments if s.key_only):
                unfixed = [k for k in vis[q] if not self.segment(k).key_only]
                if unfixed:
                    raise ValueError(
                        f"TokenLayout.visibility[{q!r}] = {vis[q]}: the key-only segment {q!r} sees {unfixed}, "
                        "which are not key-only, so its keys and values would change from step to step "
                        "and cannot be computed once per chunk")
            if fut.name not in vis[self.action.name]:
                raise ValueError(
                    f"TokenLayout.visibility[{self.action.name!r}] = {vis[self.action.name]} does not include the "
                    f"future segment {fut.name!r}: Pilot scores action-to-future attention")
            object.__setattr__(self, "visibility", vis)
        elif any(s.key_only for s in segments):
            raise ValueError(f"TokenLayout: key-only segments {[s.name for s in segments if s.key_only]} need a "
                             "visibility under which they see only key-only segments; with visibility=None "
                             "(full attention) they see the future and action tokens")
        if self.frame_grid is not None:
            grid = tuple((int(r), int(c)) for r, c in self.frame_grid)
            cells = sum(r * c for r, c in grid)
            if cells != self.tokens_per_frame or any(r < 1 or c < 1 for r, c in grid):
                raise ValueError(f"TokenLayout.frame_grid {grid} covers {cells} tokens, expected "
                                 f"tokens_per_frame = {self.tokens_per_frame}")
            object.__setattr__(self, "frame_grid", grid)

    # -- lookup -------------------------------------------------------------

    @property
    def future(self) -> Segment:
        """The future-frame segment."""
        return next(s for s in self.segments if s.role == "future")

    @property
    def action(self) -> Segment:
        """The action segment."""
        return next(s for s in self.segments if s.role == "action")

    @property
    def action_horizon(self) -> int:
        """H, the number of action tokens."""
        return self.action.length

    @property
    def names(self) -> tuple[str, ...]:
        """Segment names in sequence order."""
        return tuple(s.name for s in self.segments)

    @property
    def total(self) -> int:
        """Length of the joint sequence."""
        return sum(s.length for s in self.segments)

    @property
    def query_total(self) -> int:
        """Tokens whose queries run at every step: ``total`` less the key-only segments."""
        return sum(s.length for s in self.segments if not s.key_only)

    @property
    def key_only_names(self) -> tuple[str, ...]:
        """Names of the key-only segments, in sequence order."""
        return tuple(s.name for s in self.segments if s.key_only)

    def segment(self, name: str) -> Segment:
        """The segment called ``name`` (KeyError listing the names otherwise)."""
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(f"no segment {name!r} in layout; segments are {list(self.names)}")

    def bounds(self, name: str) -> tuple[int, int]:
        """``(start, stop)`` of a segment in the joint sequence."""
        if name not in self._offsets:
            raise KeyError(f"no segment {name!r} in layout; segments are {list(self.names)}")
        return self._offsets[name]

    def query_bounds(self, name: str) -> tuple[int, int]:
        """``(start, stop)`` of a segment among the query tokens (query coordinates:
        the layout order with the key-only segments left out; equal to
        :meth:`bounds` where there are none)."""
        if name not in self._query_offsets:
            what = "is key-only (it has no queries)" if name in self._offsets else "is not in the layout"
            raise KeyError(f"segment {name!r} {what}; query segments are "
                           f"{[n for n in self.names if n in self._query_offsets]}")
        return self._query_offsets[name]

    def visible(self, query: str) -> tuple[str, ...]:
        """Names of the key segments that segment ``query`` sees, in sequence order."""
        if self.visibility is None:
            return self.names
        seen = set(self.visibility[query])
        return tuple(n for n in self.names if n in seen)

    def check_span(self, span: tuple[str, ...], what: str) -> None:
        """Checks that ``span`` names consecutive segments in sequence order."""
        names = self.names
        if not span or any(n not in names for n in span):
            raise ValueError(f"{what}: span {span} must name segments of the layout {list(names)}")
        first = names.index(span[0])
        if tuple(names[first:first + len(span)]) != tuple(span):
            raise ValueError(f"{what}: span {span} must be consecutive segments in sequence order {list(names)}")

    def span_length(self, span: tuple[str, ...]) -> int:
        """Total tokens of the named segments."""
        return sum(self.segment(n).length for n in span)

    # -- derived layouts and masks -------------------------------------------

    def with_tokens_per_frame(self, kept: int) -> "TokenLayout":
        """The packed layout: same segments and visibility, ``kept`` tokens per frame."""
        if isinstance(kept, bool) or not isinstance(kept, int) or not 1 <= kept <= self.tokens_per_frame:
            raise ValueError(f"kept tokens per frame must be an int in [1, Ns={self.tokens_per_frame}], got {kept!r}")
        fut = self.future
        segments = tuple(Segment(s.name, self.future_frames * kept, s.role, s.key_only) if s is fut else s
                         for s in self.segments)
        return TokenLayout(segments, self.future_frames, kept, self.visibility, None)

    def visibility_mask(self, device=None) -> torch.Tensor:
        """Boolean (Nq, N) mask, ``True`` where query row i may attend key column j.

        Rows are the query tokens (``Nq = query_total``, query coordinates),
        columns every token; without key-only segments it is (N, N).

        The engine never attends through it (its attention runs per query
        block); it builds it only to check a model's own mask once per shape
        (:class:`~sparse_wam_rt.pilot.attention.LayoutAttention`).
        """
        mask = torch.zeros(self.query_total, self.total, dtype=torch.bool, device=device)
        for s in self.segments:
            if s.key_only:
                continue
            q0, q1 = self.query_bounds(s.name)
            for k in self.visible(s.name):
                k0, k1 = self.bounds(k)
                mask[q0:q1, k0:k1] = True
        return mask

    def describe(self) -> str:
        """One line, e.g. ``obs 98 | future 2x98 | action 32`` (``obs 98 (keys only)``
        for a key-only segment)."""
        parts = []
        for s in self.segments:
            if s.role == "future":
                parts.append(f"{s.name} {self.future_frames}x{self.tokens_per_frame}")
            else:
                parts.append(f"{s.name} {s.length}" + (" (keys only)" if s.key_only else ""))
        return " | ".join(parts)
