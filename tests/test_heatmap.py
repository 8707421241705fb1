"""heatmap.py: the PNG writer, the colour map and the selection heatmap,
against a cell-by-cell loop that spells out the layout (the spec in code)."""

import math

import pytest
import torch

from helpers import read_png
from sparse_wam_rt import heatmap, reference


def loop_heatmap(scores, selection, grid, cell, gap):
    """One cell at a time: frames top to bottom, views left to right, tokens
    row by row in each view; colour by score / the frame's largest (sanitised
    scores); a kept token's cell gets a white ring min(2, cell) pixels wide."""
    F, ns = scores.shape
    s = [[x if math.isfinite(x) and x > 0 else 0.0 for x in row] for row in scores.double().tolist()]
    kept = [set() for _ in range(F)]
    if selection is not None:
        for f, row in enumerate(selection.tolist()):
            kept[f].update(row)
    height = max(r for r, _ in grid) * cell
    width = sum(c for _, c in grid) * cell + gap * (len(grid) - 1)
    image = torch.full((F * height + gap * (F - 1), width, 3), 40, dtype=torch.uint8)
    m = min(2, cell)
    for f in range(F):
        peak = max(s[f])
        top, left, token = f * (height + gap), 0, 0
        for rows, cols in grid:
            for r in range(rows):
                for c in range(cols):
                    if token < ns:
                        y, x = top + r * cell, left + c * cell
                        rel = s[f][token] / peak if peak > 0 else 0.0
                        image[y:y + cell, x:x + cell] = heatmap.colormap(torch.tensor(rel))
                        if token in kept[f]:
                            image[y:y + m, x:x + cell] = 255
                            image[y + cell - m:y + cell, x:x + cell] = 255
                            image[y:y + cell, x:x + m] = 255
                            image[y:y + cell, x + cell - m:x + cell] = 255
                    token += 1
            left += cols * cell + gap
    return image


def random_selection(gen, F, ns, k):
    return torch.stack([torch.randperm(ns, generator=gen)[:k].sort().values for _ in range(F)])


@pytest.mark.parametrize("F,ns,grid,cell,gap", [
    (3, 17, ((3, 4), (2, 3)), 5, 2),          # two views, the second partly empty (12 + 6 cells, 17 tokens)
    (2, 9, ((1, 4), (2, 2), (3, 3)), 4, 0),   # a third view with no token at all, no gaps
    (1, 7, None, 3, 1),                       # default near-square grid, a cell thinner than two rings
    (4, 5, ((5, 1),), 1, 3),                  # one-pixel cells: the ring is the whole cell
])
def test_heatmap_matches_the_cell_loop(F, ns, grid, cell, gap):
    gen = torch.Generator().manual_seed(F * 100 + ns)
    scores = torch.rand(F, ns, generator=gen) ** 3
    selection = random_selection(gen, F, ns, max(1, ns // 3))
    got = heatmap.render_selection_heatmap(scores, selection, grid, cell=cell, gap=gap)
    if grid is None:
        cols = math.ceil(math.sqrt(ns))
        grid = ((math.ceil(ns / cols), cols),)
    want = loop_heatmap(scores, selection, grid, cell, gap)
    assert got.dtype == torch.uint8 and got.shape == want.shape
    assert torch.equal(got, want)


def test_heatmap_sanitises_scores_as_selection_does():
    gen = torch.Generator().manual_seed(5)
    scores = torch.rand(3, 12, generator=gen)
    scores[0, 2], scores[0, 7], scores[1, 3], scores[1, 0] = math.nan, math.inf, -0.5, -math.inf
    scores[2] = torch.tensor([math.nan, -1.0] * 6)  # a frame with nothing positive: all dark
    grid = ((3, 4),)
    got = heatmap.render_selection_heatmap(scores, None, grid, cell=3, gap=1)
    assert torch.equal(got, heatmap.render_selection_heatmap(reference.sanitised_scores(scores), None, grid,
                                                             cell=3, gap=1))
    assert torch.equal(got, loop_heatmap(scores, None, grid, 3, 1))
    dark = heatmap.colormap(torch.tensor(0.0))
    assert bool((got[2 * (9 + 1):] == dark).all())


def test_heatmap_with_repeated_positions_and_empty_selection():
    gen = torch.Generator().manual_seed(9)
    scores = torch.rand(2, 10, generator=gen) + 0.1
    grid = ((2, 5),)
    rep = torch.tensor([[3, 3, 0], [9, 9, 9]])
    assert torch.equal(heatmap.render_selection_heatmap(scores, rep, grid, cell=6),
                       loop_heatmap(scores, rep, grid, 6, 6))
    none = heatmap.render_selection_heatmap(scores, None, grid, cell=6)
    empty = heatmap.render_selection_heatmap(scores, torch.empty(2, 0, dtype=torch.int32), grid, cell=6)
    assert torch.equal(none, empty) and not bool((none == 255).all(dim=-1).any())


def test_colormap_ends_middle_and_out_of_range():
    anchors = heatmap._ANCHORS
    v = torch.tensor([0.0, 1.0, 0.5, -3.0, 7.0, math.nan, 0.125])
    got = heatmap.colormap(v)
    assert got.dtype == torch.uint8 and got.shape == (7, 3)
    assert got[0].tolist() == anchors[0].tolist() and got[1].tolist() == anchors[-1].tolist()
    assert got[2].tolist() == anchors[2].tolist()  # 0.5 of 4 segments: the middle anchor exactly
    assert torch.equal(got[3], got[0]) and torch.equal(got[4], got[1]) and torch.equal(got[5], got[0])
    assert got[6].tolist() == ((anchors[0] + anchors[1]) / 2).round().tolist()  # halfway along segment 0
    assert heatmap.colormap(torch.rand(2, 3, 4, dtype=torch.float16)).shape == (2, 3, 4, 3)


@pytest.mark.parametrize("h,w", [(1, 1), (5, 7), (3, 64)])
def test_write_png_round_trip(tmp_path, h, w):
    gen = torch.Generator().manual_seed(h * w)
    rgb = torch.randint(0, 256, (h, w, 3), dtype=torch.uint8, generator=gen)
    path = tmp_path / "x.png"
    heatmap.write_png(path, rgb)
    assert torch.equal(read_png(path), rgb)
    wide = torch.randint(0, 256, (w, h, 3), dtype=torch.uint8, generator=gen).transpose(0, 1)  # strided
    heatmap.write_png(str(path), wide)
    assert torch.equal(read_png(path), wide)


@pytest.mark.parametrize("rgb,error,match", [
    (torch.zeros(4, 4, 3), ValueError, "uint8"),
    (torch.zeros(4, 4, dtype=torch.uint8), ValueError, r"\(H, W, 3\)"),
    (torch.zeros(0, 4, 3, dtype=torch.uint8), ValueError, "at least 1 x 1"),
    ([[[0, 0, 0]]], TypeError, "torch.Tensor"),
])
def test_write_png_refuses_bad_images(tmp_path, rgb, error, match):
    with pytest.raises(error, match=match):
        heatmap.write_png(tmp_path / "x.png", rgb)
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize("kwargs,error,match", [
    (dict(score_maps=torch.rand(12)), ValueError, "score_maps must have 2 dimensions"),
    (dict(score_maps=torch.rand(2, 0)), ValueError, "F >= 1 frames of Ns >= 1"),
    (dict(score_maps=torch.ones(2, 12, dtype=torch.bool)), TypeError, "real numbers"),
    (dict(score_maps=[[1.0]]), TypeError, "score_maps must be a torch.Tensor"),
    (dict(selection=torch.tensor([[0, 12], [1, 2]])), ValueError, r"positions in \[0, 12\], expected \[0, Ns=12\)"),
    (dict(selection=torch.tensor([[-1, 2], [1, 2]])), ValueError, r"expected \[0, Ns=12\)"),
    (dict(selection=torch.tensor([[0, 1]])), ValueError, r"shape \(F=2, K\)"),
    (dict(selection=torch.tensor([[0.0, 1.0], [2.0, 3.0]])), TypeError, "integer tensor"),
    (dict(frame_grid=((2, 5),)), ValueError, "10 cells, fewer than Ns = 12"),
    (dict(frame_grid=((3, 0), (3, 4))), ValueError, "positive integers"),
    (dict(frame_grid=((2.5, 6),)), ValueError, "positive integers"),
    (dict(frame_grid=(3, 4)), TypeError, r"\(\(rows, cols\), ...\)"),
    (dict(frame_grid=()), ValueError, "positive integers"),
    (dict(cell=0), ValueError, "cell must be >= 1, got 0"),
    (dict(cell=2.0), TypeError, "cell must be an int, got float 2.0"),
    (dict(gap=-1), ValueError, "gap must be >= 0, got -1"),
])
def test_heatmap_refuses_bad_arguments(kwargs, error, match):
    args = dict(score_maps=torch.rand(2, 12), selection=torch.tensor([[0, 5], [11, 3]]), frame_grid=((3, 4),))
    args.update(kwargs)
    with pytest.raises(error, match=match):
        heatmap.render_selection_heatmap(**args)


def test_heatmap_of_a_real_selection_frames_exactly_the_kept_tokens(tmp_path):
    # select_tokens' own output on a scaled profile, written and read back as a PNG.
    gen = torch.Generator().manual_seed(3)
    scores = torch.rand(1, 4, 3, 20, generator=gen) ** 2
    sel = reference.select_tokens(scores, core=4, anchors=3, informative_layers=2)[0]  # (F=3, 7)
    maps = torch.rand(3, 20, generator=gen)
    cell = 6
    path = tmp_path / "h.png"
    heatmap.write_png(path, heatmap.render_selection_heatmap(maps, sel, ((4, 5),), cell=cell, gap=2))
    img = read_png(path)
    for f in range(3):
        for j in range(20):
            y, x = f * (4 * cell + 2) + (j // 5) * cell, (j % 5) * cell
            corner_white = bool((img[y, x] == 255).all())
            assert corner_white == (j in sel[f].tolist())
