"""Rotary position embeddings: 3D (frame, row, column) for video, 1D for actions.

Tables are per token: ``(N, d)`` float32 holding ``[cos | sin]`` of the ``d/2``
rotation angles, so that a packed sequence gets its positions by gathering
rows. Rotation uses the rotate-half convention.

3D RoPE splits the ``d/2`` frequency pairs into three sections like Wan2.x:
columns and rows get ``floor(d/6)`` pairs each, frames get the rest; each
section has its own geometric frequency ladder.
"""

from __future__ import annotations

import torch

__all__ = ["video_positions", "rope_angles_1d", "rope_angles_3d", "rope_table", "apply_rope"]


def _ladder(pairs: int, theta: float) -> torch.Tensor:
    """theta ** (-i / pairs), i < pairs, float64 (pairs,)."""
    return theta ** (-torch.arange(pairs, dtype=torch.float64) / pairs)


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
    """Angles (N, d/2) float64 for (t, row, col) positions (N, 3)."""
    pairs = head_dim // 2
    spatial = pairs // 3
    sections = (pairs - 2 * spatial, spatial, spatial)
    parts = [positions[:, a:a + 1] * _ladder(n, theta)[None] for a, n in enumerate(sections) if n > 0]
    return torch.cat(parts, dim=1)


def rope_angles_1d(positions: torch.Tensor, head_dim: int, theta: float = 10000.0) -> torch.Tensor:
    """Angles (N, d/2) float64 for 1D positions (N,)."""
    return positions.double()[:, None] * _ladder(head_dim // 2, theta)[None]


def rope_table(angles: torch.Tensor) -> torch.Tensor:
    """``[cos | sin]`` (N, d) float32 from angles (N, d/2)."""
    return torch.cat([angles.cos(), angles.sin()], dim=-1).float()


def apply_rope(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """Rotates ``x`` (B, heads, N, d) by ``table`` (1 or B, N, d) ``[cos | sin]``.

    Computed in float32, returned in ``x.dtype``.
    """
    half = x.shape[-1] // 2
    cos, sin = table[:, None, :, :half], table[:, None, :, half:]
    x1, x2 = x[..., :half].float(), x[..., half:].float()
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1).to(x.dtype)
