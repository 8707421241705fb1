"""pilot/measures.py (score maps and overlaps) and timing.py, on the CPU:
hand-written references on random inputs, edge cases, bad arguments."""

import math

import pytest
import torch

from sparse_wam_rt import ops, reference, timing
from sparse_wam_rt.pilot import measures


def hand_overlap_mean(maps_a, maps_b):
    """Mean of sum_j min(p, q) over (sample, frame) rows where both maps have mass."""
    values = []
    for a, b in zip(maps_a.reshape(-1, maps_a.shape[-1]), maps_b.reshape(-1, maps_b.shape[-1])):
        if a.sum() > 0 and b.sum() > 0:
            values.append(sum(min(x, y) for x, y in zip((a / a.sum()).tolist(), (b / b.sum()).tolist())))
    return sum(values) / len(values) if values else math.nan


def mirrored_near_tie():
    """Two layers whose float32 qualities are equal and whose float64 ones
    are not (the second a mirror image of the first, one score moved by one
    ulp), found by search; the core-layer choice differs between the two."""
    gen = torch.Generator().manual_seed(1)
    a = torch.rand(2, 16, generator=gen) ** 4 * 0.05
    for f in range(2):
        for j in range(16):
            for direction in (1.0, -1.0):
                b = a.flip(-1).clone()
                b[f, j] = torch.nextafter(b[f, j], torch.tensor(direction))
                s = torch.stack([a, b])[None]
                q32, q64 = ops.layer_quality(s)[2][0], reference._layer_quality64(s)[2][0]
                if q32[0] == q32[1] and q64[0] != q64[1]:
                    return s
    pytest.skip("no near-tie found for this seed")


def test_core_score_maps_rank_as_the_selection_does():
    # With no anchors the pool is every position, so each frame's core tokens
    # are exactly the top Kc of its map: the map must be the selection's own V.
    gen = torch.Generator().manual_seed(2)
    for scores in (torch.rand(3, 5, 4, 23, generator=gen) ** 3, mirrored_near_tie()):
        B, L, F, Ns = scores.shape
        for k_layers in (1, 2, L + 3):
            maps = measures.core_score_maps(scores, k_layers)
            assert maps.dtype == torch.float64 and maps.shape == (B, F, Ns)
            chosen = reference.select_tokens(scores, core=3, anchors=0, informative_layers=k_layers)
            top = torch.stack([torch.stack([reference.topk_indices(maps[b, f], 3).sort().values
                                            for f in range(F)]) for b in range(B)])
            assert torch.equal(chosen, top)


def test_core_score_maps_against_a_hand_formula():
    gen = torch.Generator().manual_seed(0)
    s = torch.rand(2, 5, 3, 20, generator=gen) ** 3
    s[0, 1, 2, 4], s[1, 3, 0, 0] = -1.0, math.nan  # count as 0
    clean = torch.where(torch.isfinite(s) & (s > 0), s, torch.zeros_like(s)).double()
    _, _, Q = reference._layer_quality64(s)
    got = measures.core_score_maps(s, 2)
    for b in range(2):
        top = reference.topk_indices(Q[b], 2)
        q = Q[b, top]
        torch.testing.assert_close(got[b], (q[:, None, None] * clean[b, top]).sum(0) / q.sum(), rtol=1e-12, atol=0)


@pytest.mark.parametrize("k,error,match", [
    (0, ValueError, "informative_layers( must be >= 1, got |=)0"),
    (-1, ValueError, "informative_layers( must be >= 1, got |=)-1"),
    (2.5, TypeError, "informative_layers must be an int, got float 2.5"),
    (True, TypeError, "informative_layers must be an int, got bool True"),
])
def test_informative_layers_is_checked(k, error, match):
    s = torch.rand(2, 4, 3, 8)
    for call in (lambda: measures.core_score_maps(s, k), lambda: measures.cross_step_overlap([s, s], k),
                 lambda: measures.cross_frame_overlap([s], k),
                 lambda: reference.select_tokens(s, core=1, anchors=1, informative_layers=k)):
        with pytest.raises(error, match=match):
            call()


def test_overlaps_against_a_hand_loop_with_massless_frames_left_out():
    gen = torch.Generator().manual_seed(4)
    steps = [torch.rand(2, 3, 4, 11, generator=gen) ** 2 for _ in range(3)]
    steps[1][0, :, 2] = 0.0        # sample 0, frame 2 of step 1 has no mass
    steps[2][1, :, 0] = -math.inf  # sanitised to 0: no mass either
    maps = [measures.core_score_maps(s, 2) for s in steps]
    want_step = hand_overlap_mean(torch.stack(maps[:-1]), torch.stack(maps[1:]))
    assert math.isclose(measures.cross_step_overlap(steps, 2), want_step, rel_tol=1e-12)
    want_frame = hand_overlap_mean(torch.stack([m[:, :-1] for m in maps]), torch.stack([m[:, 1:] for m in maps]))
    assert math.isclose(measures.cross_frame_overlap(steps, 2), want_frame, rel_tol=1e-12)
    # identical steps overlap fully, even with massless frames among them
    assert math.isclose(measures.cross_step_overlap([steps[1], steps[1]], 2), 1.0, rel_tol=1e-12)


def test_overlaps_without_a_pair_are_nan():
    s = torch.rand(1, 2, 3, 5)
    zero = torch.zeros(1, 2, 3, 5)
    assert math.isnan(measures.cross_step_overlap([s], 1))
    assert math.isnan(measures.cross_step_overlap([], 1))
    assert math.isnan(measures.cross_step_overlap([zero, zero], 1))
    assert math.isnan(measures.cross_frame_overlap([s[:, :, :1]], 1))  # F = 1
    assert math.isnan(measures.cross_frame_overlap([zero], 1))
    assert math.isnan(measures.cross_frame_overlap([], 1))


def test_overlap_steps_of_different_shapes_are_refused():
    with pytest.raises(ValueError, match="one shape"):
        measures.cross_step_overlap([torch.rand(1, 2, 3, 5), torch.rand(2, 2, 3, 5)], 1)
    with pytest.raises(TypeError, match="list of"):
        measures.cross_step_overlap(torch.rand(2, 1, 2, 3, 5), 1)


def test_normalise_and_overlap():
    p = torch.tensor([[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]])
    torch.testing.assert_close(measures.normalise(p * 7), p.double())
    tiny = measures.normalise(torch.tensor([1e-310, 1e-310], dtype=torch.float64))
    assert tiny.tolist() == [0.5, 0.5]  # subnormal masses divide by themselves
    half = measures.normalise(torch.tensor([40000.0, 40000.0], dtype=torch.float16))
    assert half.tolist() == [0.5, 0.5]  # summed in float64, not overflowing float16
    for bad in (torch.tensor([math.inf, 1.0]), torch.tensor([math.nan, 1.0]), torch.tensor([-0.5, 1.5])):
        with pytest.raises(ValueError, match="finite and non-negative"):
            measures.normalise(bad)
    with pytest.raises(TypeError, match="floating-point"):
        measures.normalise(torch.tensor([1, 2]))
    assert measures.overlap(p[0], p[0]) == 1 and measures.overlap(p[0], torch.tensor([0.0, 0.0, 1.0])) == 0
    with pytest.raises(ValueError, match=r"same shape, got \(1,\) and \(5,\)"):
        measures.overlap(torch.tensor([1.0]), torch.full((5,), 0.2))


def test_timing_arguments_are_checked():
    calls = []
    out, ms = timing.timed(lambda: calls.append(1) or 7, "cpu")
    assert out == 7 and ms >= 0 and calls == [1]
    median, samples = timing.median_ms(lambda: calls.append(1), "cpu", warmup=2, runs=3)
    assert len(samples) == 3 and median == sorted(samples)[1] and len(calls) == 1 + 5
    for kwargs, error, match in ((dict(warmup=0, runs=0), ValueError, "runs must be >= 1, got 0"),
                                 (dict(warmup=-1, runs=2), ValueError, "warmup must be >= 0, got -1"),
                                 (dict(warmup=0, runs=2.0), TypeError, "runs must be an int, got float 2.0")):
        with pytest.raises(error, match=match):
            timing.median_ms(lambda: None, "cpu", **kwargs)
    with pytest.raises(ValueError, match="'cpu' or 'cuda\\[:N\\]', got meta"):
        timing.timed(lambda: None, "meta")
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="sees no CUDA device"):
            timing.timed(lambda: None, "cuda")
