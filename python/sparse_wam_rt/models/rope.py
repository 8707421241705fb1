"""Rotary position embeddings: 3D (frame, row, column) for video, 1D for actions.

Tables are per token: ``(N, 2, d)`` holding ``[cos | cos]`` and ``[-sin | sin]``
of the ``d/2`` rotation angles (rotate-half convention), so that a packed
sequence gets its positions by gathering rows and a rotation is three
elementwise kernels: ``x * cos + rotate_half(x) * sin``. The angles are
float64; the table is stored in the model's dtype (as most bf16 inference
stacks do), which keeps the rotation in the activations' precision.

3D RoPE splits the ``d/2`` frequency pairs into three sections like Wan2.x:
columns and rows get ``floor(d/6)`` pairs each, frames get the rest; each
section has its own geometric frequency ladder.
"""

from __future__ import annotations

import torch

__all__ = ["video_positions", "rope_angles_1d", "rope_angles_3d", "rope_table", "rope_factors", "rotate",
           "apply_rope"]


def _ladder(pairs: int, theta: float) -> torch.Tensor:
    """theta ** (-i / pairs), i < pairs, float64 (pairs,)."""
    return theta ** (-torch.arange(pairs, dtype=torch.float64) / pairs)


def _check_head_dim(head_dim, least: int) -> None:
    if isinstance(head_dim, bool) or not isinstance(head_dim, int) or head_dim < least or head_dim % 2:
        raise ValueError(f"head_dim must be an even int >= {least}, got {head_dim!r}")


def video_positions(frame_grid, frames: int, first_frame: int = 0) -> torch.Tensor:
    """(t, row, col) positions of ``frames`` latent frames, frame-major.

    Camera views sit side by side: view v's columns are offset by the widths
    of the views before it. Returns float64 (frames * Ns, 3).
    """
    per_frame, col0 = [], 0
    for rows, cols in frame_grid:
        r, c = torch.meshgrid(torch.arange(rows), torch.arange(cols), indexing="ij")
        per_frame.append(torch.stack([r.flatten(), c.flatten() + col0], dim=1))
        col0 += cols
    rc = torch.cat(per_frame).double()  # (Ns, 2)
    t = torch.arange(first_frame, first_frame + frames, dtype=torch.float64)
    t = t.repeat_interleave(rc.shape[0])[:, None]
    return torch.cat([t, rc.repeat(frames, 1)], dim=1)


def rope_angles_3d(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Angles (N, d/2) float64 for (t, row, col) positions (N, 3); d even, >= 6."""
    if positions.dim() != 2 or positions.shape[1] != 3:
        raise ValueError(f"rope_angles_3d: positions must be (N, 3), got {tuple(positions.shape)}")
    _check_head_dim(head_dim, 6)
    pairs = head_dim // 2
    spatial = pairs // 3
    sections = (pairs - 2 * spatial, spatial, spatial)
    parts = [positions[:, a:a + 1] * _ladder(n, theta)[None] for a, n in enumerate(sections) if n > 0]
    return torch.cat(parts, dim=1)


def rope_angles_1d(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Angles (N, d/2) float64 for 1D positions (N,); d even, >= 2."""
    if positions.dim() != 1:
        raise ValueError(f"rope_angles_1d: positions must be (N,), got {tuple(positions.shape)}")
    _check_head_dim(head_dim, 2)
    return positions.double()[:, None] * _ladder(head_dim // 2, theta)[None]


def rope_table(angles: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``(N, 2, d)`` table in ``dtype`` from angles (N, d/2): row 0 ``[cos | cos]``, row 1 ``[-sin | sin]``."""
    cos, sin = angles.cos(), angles.sin()
    return torch.stack([torch.cat([cos, cos], dim=-1), torch.cat([-sin, sin], dim=-1)], dim=1).to(dtype)


def rope_factors(table: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(cos, sin)`` of a :func:`rope_table` (1 or B, N, 2, d), each a (1 or B, N, 1, d) view
    that broadcasts over heads. Made once per forward and shared by every layer's
    queries and keys (each view is a host-side op on the GPU's eager path)."""
    if table.dim() != 4 or table.shape[2] != 2:
        raise ValueError(f"rope_factors: table must be (1 or B, N, 2, d), got {tuple(table.shape)}")
    return table[:, :, None, 0], table[:, :, None, 1]


def rotate(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotates ``x`` (B, N, heads, d) by :func:`rope_factors` ``(cos, sin)`` (1 or B, N, 1, d).

    Tokens on dim 1, heads on dim 2 (the layout the QKV projection produces,
    so no transpose is needed). Returns a new tensor in ``x.dtype``.
    """
    if cos.shape[1] != x.shape[1] or cos.shape[-1] != x.shape[-1]:
        raise ValueError(f"rotate: rope factors must be (1 or B, N, 1, d) = (., {x.shape[1]}, 1, {x.shape[-1]}), "
                         f"got {tuple(cos.shape)}")
    half = x.shape[-1] // 2
    rotated = torch.cat([x[..., half:], x[..., :half]], dim=-1)
    out = torch.addcmul(x * cos, rotated, sin)
    # A table in another dtype promotes the result; the contract is x's dtype. The model's
    # own table is in its dtype, so its steps skip the cast (and its dispatch).
    return out if out.dtype == x.dtype else out.to(x.dtype)


def apply_rope(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Rotates ``x`` (B, N, heads, d) by ``table`` (1 or B, N, 2, d) from :func:`rope_table`:
    :func:`rotate` by its :func:`rope_factors`. Returns a new tensor in ``x.dtype``."""
    return rotate(x, *rope_factors(table))
