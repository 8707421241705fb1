"""Heatmaps of per-frame scores with the selected tokens marked, as PNG.

No plotting library: a tiny PNG writer (zlib + CRC32 chunks, 8-bit RGB) and
a few lines of rasterising. One row per future frame; each frame shows its
camera views side by side (``TokenLayout.frame_grid``); a cell per token,
coloured by its score relative to the frame's maximum; kept tokens get a
white frame.
"""

from __future__ import annotations

import math
import struct
import zlib

import torch

__all__ = ["write_png", "render_selection_heatmap", "colormap"]

# Anchor colours of a dark-to-bright map (black, purple, orange, yellow).
_ANCHORS = torch.tensor([[0, 0, 4], [87, 16, 110], [188, 55, 84], [249, 142, 9], [252, 255, 164]],
                        dtype=torch.float64)


def colormap(values: torch.Tensor) -> torch.Tensor:
    """uint8 (..., 3) colours of values in [0, 1]."""
    v = values.double().clamp(0, 1) * (len(_ANCHORS) - 1)
    lo = v.floor().long().clamp(max=len(_ANCHORS) - 2)
    frac = (v - lo)[..., None]
    rgb = _ANCHORS[lo] * (1 - frac) + _ANCHORS[lo + 1] * frac
    return rgb.round().to(torch.uint8)


def write_png(path, rgb: torch.Tensor) -> None:
    """Writes uint8 (H, W, 3) as an 8-bit RGB PNG."""
    if rgb.dim() != 3 or rgb.shape[2] != 3 or rgb.dtype != torch.uint8:
        raise ValueError(f"rgb must be uint8 (H, W, 3), got {rgb.dtype} {tuple(rgb.shape)}")
    h, w, _ = rgb.shape
    rows = torch.cat([torch.zeros(h, 1, dtype=torch.uint8), rgb.reshape(h, w * 3)], dim=1)  # filter 0
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)
    png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + chunk(b"IDAT", zlib.compress(rows.contiguous().numpy().tobytes(), 9)) + chunk(b"IEND", b""))
    with open(path, "wb") as f:
        f.write(png)


def render_selection_heatmap(score_maps: torch.Tensor, selection: torch.Tensor | None, frame_grid=None,
                             cell: int = 12, gap: int = 6) -> torch.Tensor:
    """uint8 (H, W, 3) image of per-frame scores with kept tokens framed.

    Args:
        score_maps: (F, Ns) scores of one sample.
        selection: (F, K) kept positions of each frame, or ``None``.
        frame_grid: ``((rows, cols), ...)`` per camera view; default one
            near-square view.
        cell: pixels per token. gap: pixels between views and frames.
    """
    frames, ns = score_maps.shape
    if frame_grid is None:
        cols = math.ceil(math.sqrt(ns))
        frame_grid = ((math.ceil(ns / cols), cols),)
    cells = sum(r * c for r, c in frame_grid)
    if cells < ns:
        raise ValueError(f"frame_grid {frame_grid} has {cells} cells, fewer than Ns = {ns}")
    kept = torch.zeros(frames, ns, dtype=torch.bool)
    if selection is not None:
        kept.scatter_(1, selection.cpu().long(), True)
    maps = score_maps.detach().double().cpu()
    peak = maps.amax(dim=1, keepdim=True)
    rel = torch.where(peak > 0, maps / peak.clamp_min(1e-300), torch.zeros_like(maps))
    colours = colormap(rel)  # (F, Ns, 3)
    height = max(r for r, _ in frame_grid) * cell
    width = sum(c for _, c in frame_grid) * cell + gap * (len(frame_grid) - 1)
    image = torch.full((frames * height + gap * (frames - 1), width, 3), 40, dtype=torch.uint8)
    for f in range(frames):
        top, left, token = f * (height + gap), 0, 0
        for rows, cols in frame_grid:
            for r in range(rows):
                for c in range(cols):
                    if token >= ns:
                        break
                    y, x = top + r * cell, left + c * cell
                    image[y:y + cell, x:x + cell] = colours[f, token]
                    if kept[f, token]:
                        image[y:y + cell, x:x + 2] = 255
                        image[y:y + cell, x + cell - 2:x + cell] = 255
                        image[y:y + 2, x:x + cell] = 255
                        image[y + cell - 2:y + cell, x:x + cell] = 255
                    token += 1
            left += cols * cell + gap
    return image
