"""Heatmaps of per-frame scores with the selected tokens marked, as PNG.

No plotting library: a tiny PNG writer (zlib + CRC32 chunks, 8-bit RGB) and
a few tensor operations of rasterising. One row per future frame; each frame
shows its camera views side by side (``TokenLayout.frame_grid``); a cell per
token, coloured by its score relative to the frame's maximum; kept tokens get
a white frame.
"""

from __future__ import annotations

import math
import os
import struct
import zlib

import torch

from .fields import int_arg, is_int
from .reference import sanitised_scores

__all__ = ["write_png", "render_selection_heatmap", "colormap"]

# Anchor colours of a dark-to-bright map (black, purple, orange, yellow).
_ANCHORS = torch.tensor([[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]],
                        dtype=torch.float64)
_BACKGROUND = 40  # grey of the gaps and of grid cells past the frame's last token
_MARK = 255       # white frame of a kept token
_MARK_WIDTH = 2   # pixels of that frame on each side of a cell


def _real_tensor(name: str, t, dims: int | None = None) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dtype == torch.bool or t.is_complex():
        raise TypeError(f"{name} must hold real numbers, got {t.dtype}")
    if dims is not None and t.dim() != dims:
        raise ValueError(f"{name} must have {dims} dimensions, got shape {tuple(t.shape)}")


def colormap(values: torch.Tensor) -> torch.Tensor:
    """Colours of values in [0, 1] on a dark-to-bright map.

    Args:
        values: (...) real tensor, any device. Values outside [0, 1] are
            clamped; NaN is drawn as 0.
    Returns:
        uint8 (..., 3) RGB on the CPU.
    """
    _real_tensor("values", values)
    v = torch.nan_to_num(values.detach().cpu().double(), nan=0.0).clamp(0, 1) * (len(_ANCHORS) - 1)
    lo = v.floor().long().clamp(max=len(_ANCHORS) - 2)
    frac = (v - lo)[..., None]
    rgb = _ANCHORS[lo] * (1 - frac) + _ANCHORS[lo + 1] * frac
    return rgb.round().to(torch.uint8)


def write_png(path: str | os.PathLike, rgb: torch.Tensor) -> None:
    """Writes an image as an 8-bit RGB PNG (no filtering, zlib level 9).

    Args:
        path: the file to write (replaced if it exists).
        rgb: uint8 (H, W, 3), H and W >= 1, any device and strides.
    """
    if not isinstance(rgb, torch.Tensor):
        raise TypeError(f"rgb must be a torch.Tensor, got {type(rgb).__name__}")
    if rgb.dim() != 3 or rgb.shape[2] != 3 or rgb.dtype != torch.uint8:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {tuple(rgb.shape)}")
    h, w, _ = rgb.shape
    if h < 1 or w < 1:
        raise ValueError(f"rgb must be at least 1 x 1 pixels (PNG has no empty images), got {tuple(rgb.shape)}")
    rgb = rgb.detach().cpu()
    rows = torch.cat([torch.zeros(h, 1, dtype=torch.uint8), rgb.reshape(h, w * 3)], dim=1)  # filter 0

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(rows.contiguous().numpy().tobytes(), 9)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)


def _check_grid(frame_grid, ns: int) -> tuple[tuple[int, int], ...]:
    try:
        grid = tuple((r, c) for r, c in frame_grid)
    except (TypeError, ValueError):
        raise TypeError(f"frame_grid must be ((rows, cols), ...), got {frame_grid!r}") from None
    if not grid or not all(is_int(x) and x >= 1 for view in grid for x in view):
        raise ValueError(f"frame_grid must be ((rows, cols), ...) of positive integers, got {frame_grid!r}")
    grid = tuple((int(r), int(c)) for r, c in grid)
    cells = sum(r * c for r, c in grid)
    if cells < ns:
        raise ValueError(f"frame_grid {grid} has {cells} cells, fewer than Ns = {ns}")
    return grid


def render_selection_heatmap(score_maps: torch.Tensor, selection: torch.Tensor | None, frame_grid=None,
                             cell: int = 12, gap: int = 6) -> torch.Tensor:
    """Image of one sample's per-frame scores with its kept tokens framed.

    Each frame is a row of the image (frames top to bottom, ``gap`` pixels
    apart); within it, its camera views side by side, each a grid of cells
    filled with its tokens row by row, in token order. A cell's colour is the
    token's score over its frame's largest (``colormap``); scores are
    sanitised as selection does (``reference.sanitised_scores``: negative
    and non-finite count as 0), and a frame whose scores are all 0 is drawn
    dark. Grid cells past the frame's last token stay grey.

    Args:
        score_maps: (F, Ns) real scores of one sample, F, Ns >= 1, any device.
        selection: (F, K) integer kept positions of each frame, each in
            [0, Ns) (repeats allowed), any device; or ``None``: nothing framed.
        frame_grid: ``((rows, cols), ...)``, one per camera view, with at
            least Ns cells in all; default one near-square view.
        cell: pixels per token, >= 1 (from 5 on, the white frame of a kept
            token leaves its colour visible). gap: pixels between views and
            frames, >= 0.
    Returns:
        uint8 (H, W, 3) RGB on the CPU, ``H = F * rows_max * cell + (F - 1) *
        gap``, ``W = sum(cols) * cell + (views - 1) * gap``.
    """
    _real_tensor("score_maps", score_maps, dims=2)
    frames, ns = score_maps.shape
    if frames < 1 or ns < 1:
        raise ValueError(f"score_maps must have F >= 1 frames of Ns >= 1 tokens, got {tuple(score_maps.shape)}")
    if frame_grid is None:
        cols = math.ceil(math.sqrt(ns))
        frame_grid = ((math.ceil(ns / cols), cols),)
    grid = _check_grid(frame_grid, ns)
    cell = int_arg("cell", cell, 1)
    gap = int_arg("gap", gap, 0)
    kept = torch.zeros(frames, ns, dtype=torch.bool)
    if selection is not None:
        if not isinstance(selection, torch.Tensor) or selection.dtype.is_floating_point or \
                selection.is_complex() or selection.dtype == torch.bool:
            raise TypeError(f"selection must be an integer tensor, got "
                            f"{selection.dtype if isinstance(selection, torch.Tensor) else type(selection).__name__}")
        if selection.dim() != 2 or selection.shape[0] != frames:
            raise ValueError(f"selection must have shape (F={frames}, K), got {tuple(selection.shape)}")
        sel = selection.detach().cpu().long()
        if sel.numel() and (sel.min() < 0 or sel.max() >= ns):
            raise ValueError(f"selection holds positions in [{int(sel.min())}, {int(sel.max())}], "
                             f"expected [0, Ns={ns})")
        kept.scatter_(1, sel, True)

    maps = sanitised_scores(score_maps.detach().cpu())
    peak = maps.amax(dim=1, keepdim=True)
    rel = torch.where(peak > 0, maps / peak.clamp_min(1e-300), torch.zeros_like(maps))
    colours = colormap(rel)  # (F, Ns, 3)
    # The white frame of one cell, tiled over a view's cells below.
    border = torch.zeros(cell, cell, dtype=torch.bool)
    m = min(_MARK_WIDTH, cell)
    border[:m, :] = border[-m:, :] = border[:, :m] = border[:, -m:] = True

    height = max(r for r, _ in grid) * cell
    width = sum(c for _, c in grid) * cell + gap * (len(grid) - 1)
    image = torch.full((frames, height, width, 3), _BACKGROUND, dtype=torch.uint8)
    left, first = 0, 0
    for rows, cols in grid:
        n = min(rows * cols, ns - first)  # tokens in this view (the last views may hold fewer, or none)
        if n > 0:
            view = torch.full((frames, rows * cols, 3), _BACKGROUND, dtype=torch.uint8)
            view[:, :n] = colours[:, first:first + n]
            marked = torch.zeros(frames, rows * cols, dtype=torch.bool)
            marked[:, :n] = kept[:, first:first + n]
            # (F, rows, cols) cells -> (F, rows * cell, cols * cell) pixels
            pixels = view.view(frames, rows, cols, 3).repeat_interleave(cell, 1).repeat_interleave(cell, 2)
            ring = marked.view(frames, rows, cols).repeat_interleave(cell, 1).repeat_interleave(cell, 2)
            ring &= border.repeat(rows, cols)
            pixels[ring] = _MARK
            image[:, :rows * cell, left:left + cols * cell] = pixels
        left += cols * cell + gap
        first += rows * cols
    # Frames one under another, `gap` grey rows between them.
    spacer = torch.full((gap, width, 3), _BACKGROUND, dtype=torch.uint8)
    parts = []
    for f in range(frames):
        if f:
            parts.append(spacer)
        parts.append(image[f])
    return torch.cat(parts)
