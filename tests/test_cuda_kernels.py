"""CUDA-only checks of the GPU kernels (csrc/cuda): the cases the device-
parametrised tests in test_ops.py do not reach. Every op is compared with
sparse_wam_rt.reference (scores also with a float64 materialised attention) on
fresh random inputs: odd sizes, the vector / scalar / tensor-core paths, GQA
ratios, masks, strided and misaligned inputs, large shapes, adversarial
selection inputs, poisoned outputs, other streams and CUDA-graph replay.

Skipped without a GPU or without CUDA kernels in the build.
"""

import math
import os
import subprocess
import sys
import zlib

import pytest
import torch

import sparse_wam_rt as swr
from sparse_wam_rt import reference as ref

from helpers import materialised_scores64, poison_allocator, poison_for_outputs, scoring_inputs

pytestmark = pytest.mark.skipif(
    not (torch.cuda.is_available() and swr.cuda_kernels_built()),
    reason="needs a CUDA device and a build with the CUDA kernels")

CUDA = torch.device("cuda")
FLOATS = [torch.float32, torch.float16, torch.bfloat16]


@pytest.fixture
def g(request):
    return torch.Generator().manual_seed(zlib.crc32(request.node.nodeid.encode()))


def scores_cuda(inp, **kw):
    args = [inp[k].to(CUDA) for k in ("q_act", "k_fut", "lse", "alpha")]
    visible = None if inp["visible"] is None else inp["visible"].to(CUDA)
    # After the inputs' copies, so that the poisoned block is left for the output.
    poison_allocator(4 * inp["q_act"].shape[0] * inp["F"] * inp["Ns"])
    out = swr.action_future_scores(*args, visible=visible, **kw)
    assert out.dtype == torch.float32 and out.is_cuda
    assert torch.isfinite(out).all()
    return out.cpu()


# --------------------------------------------------------------------------
# action_future_scores
# --------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("d", [64, 72, 128, 256, 40])
@pytest.mark.parametrize("Nh,Nkv", [(4, 4), (8, 4), (8, 2), (8, 1)])
def test_scores_vs_float64_attention(g, dtype, d, Nh, Nkv):
    # (8, 1): 4 x 8 = 32 query rows per kv head, two tensor-core row tiles.
    inp = scoring_inputs(g, B=2, Nh=Nh, Nkv=Nkv, H=8, d=d, F=2, Ns=97, obs=11, dtype=dtype,
                         with_visible=True)
    got = scores_cuda(inp)
    oracle = materialised_scores64(inp).float()
    torch.testing.assert_close(got, oracle, rtol=2e-5, atol=1e-8)
    expected = ref.action_future_scores(inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"],
                                        visible=inp["visible"])
    torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-8)


@pytest.mark.parametrize("dtype", FLOATS)
def test_scores_an_infinite_key_scores_zero_as_on_the_cpu(g, dtype):
    # 4 query rows per kv head: the tensor-core tile's 12 padding rows meet the
    # -inf key too (0 * -inf), and must add nothing to its column.
    inp = scoring_inputs(g, B=1, Nh=2, Nkv=2, H=8, d=64, F=2, Ns=33, obs=5, dtype=dtype)
    q, k = inp["q_act"].clone(), inp["k_fut"].clone()
    q[:, 0, :, 0] = q[:, 0, :, 0].abs() + 0.25  # every query of kv head 0 gives that key a -inf logit
    k[0, 0, 7, 0] = float("-inf")
    inp = {**inp, "q_act": q, "k_fut": k}
    expected = swr.action_future_scores(q, k, inp["lse"], inp["alpha"])  # the CPU kernel
    assert torch.isfinite(expected).all()
    torch.testing.assert_close(scores_cuda(inp), expected, rtol=2e-5, atol=1e-8)


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("H,F", [(32, 8), (32, 2), (32, 32), (12, 3)])
@pytest.mark.parametrize("with_visible", [False, True])
def test_scores_group_shapes(g, dtype, H, F, with_visible):
    # G = 4 (Cosmos), 16 (FastWAM), 1, and a G that is not a power of two.
    inp = scoring_inputs(g, B=3, Nh=6, Nkv=3, H=H, d=128, F=F, Ns=41, obs=7, dtype=dtype,
                         with_visible=with_visible)
    got = scores_cuda(inp)
    expected = ref.action_future_scores(inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"],
                                        visible=inp["visible"])
    torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-8)


@pytest.mark.parametrize("dtype", FLOATS)
def test_scores_strided_views_and_fallbacks(g, dtype):
    B, Nh, Nkv, H, d, F, Ns = 2, 8, 2, 8, 128, 4, 53
    inp = scoring_inputs(g, B=B, Nh=Nh, Nkv=Nkv, H=H, d=d, F=F, Ns=Ns, obs=5, dtype=dtype,
                         with_visible=True)
    q, k = inp["q_act"].to(CUDA), inp["k_fut"].to(CUDA)
    lse, alpha, vis = inp["lse"].to(CUDA), inp["alpha"].to(CUDA), inp["visible"].to(CUDA)
    expected = ref.action_future_scores(inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"],
                                        visible=inp["visible"], scale=0.07)
    variants = {
        # (B, L, heads, d) storage seen as (B, heads, L, d): the usual layout.
        "transposed": (q.transpose(1, 2).contiguous().transpose(1, 2),
                       k.transpose(1, 2).contiguous().transpose(1, 2)),
        # stride(-1) != 1: the launcher takes a contiguous copy.
        "d-strided": (q.transpose(-1, -2).contiguous().transpose(-1, -2),
                      k.transpose(-1, -2).contiguous().transpose(-1, -2)),
        # one element off 16-byte alignment: element-wise loads.
        "misaligned": (torch.cat([q.new_zeros(B, Nh, H, 1), q], -1)[..., 1:],
                       torch.cat([k.new_zeros(B, Nkv, F * Ns, 1), k], -1)[..., 1:]),
        # a slice of a bigger key tensor (an offset into the sequence).
        "sliced": (q, torch.cat([k.new_zeros(B, Nkv, 3, d), k], 2)[:, :, 3:]),
    }
    for name, (qv, kv) in variants.items():
        if name == "misaligned":
            assert qv.data_ptr() % 16 != 0
        # Else the output would reuse the last variant's freed (correct) block.
        poison_allocator(4 * B * F * Ns)
        got = swr.action_future_scores(qv, kv, lse, alpha, visible=vis, scale=0.07).cpu()
        torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-8, msg=name)
    # lse and alpha in 16-bit, lse non-contiguous: converted by the launcher.
    lse_t = lse.transpose(0, 1).contiguous().transpose(0, 1)
    assert not lse_t.is_contiguous()
    got = swr.action_future_scores(q, k, lse_t, alpha.half(), visible=vis, scale=0.07).cpu()
    expected16 = ref.action_future_scores(inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"].half(),
                                          visible=inp["visible"], scale=0.07)
    torch.testing.assert_close(got, expected16, rtol=2e-5, atol=1e-8)


@pytest.mark.parametrize("d", [100, 20, 8])
def test_scores_small_and_odd_head_dims(g, d):
    # d not a multiple of 8 (16-bit) / 4 (fp32): scalar loads on every path.
    for dtype in FLOATS:
        inp = scoring_inputs(g, B=1, Nh=4, Nkv=2, H=4, d=d, F=2, Ns=33, obs=3, dtype=dtype)
        got = scores_cuda(inp)
        torch.testing.assert_close(got, materialised_scores64(inp).float(), rtol=2e-5, atol=1e-8)


def test_scores_head_dim_above_256_is_a_clear_error(g):
    inp = scoring_inputs(g, B=1, Nh=2, Nkv=1, H=2, d=264, F=1, Ns=4, obs=1, dtype=torch.bfloat16)
    with pytest.raises(RuntimeError, match="at most 256"):
        scores_cuda(inp)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float32])
def test_scores_large_shape(g, dtype):
    # F*Ns = 32768 keys, enough work for several key rounds per warp.
    B, Nh, Nkv, H, d, F, Ns = 2, 16, 8, 32, 128, 8, 4096
    gen = torch.Generator(device=CUDA).manual_seed(int(torch.randint(0, 2**31, (1,), generator=g)))
    q = torch.randn(B, Nh, H, d, device=CUDA, generator=gen).to(dtype)
    k = torch.randn(B, Nkv, F * Ns, d, device=CUDA, generator=gen).to(dtype)
    logits = torch.einsum("bhqd,bhkd->bhqk", q.float(), k.float().repeat_interleave(Nh // Nkv, 1)) * d ** -0.5
    lse = torch.logsumexp(logits, -1) + 0.5  # as if other keys held some mass
    alpha = torch.rand(F, H // F, device=CUDA, generator=gen) + 0.25  # distinct per frame and query
    alpha /= alpha.sum(1, keepdim=True)
    vis = torch.rand(H, F * Ns, device=CUDA, generator=gen) > 0.1
    got = swr.action_future_scores(q, k, lse, alpha, visible=vis)
    expected = ref.action_future_scores(q, k, lse, alpha, visible=vis)
    torch.testing.assert_close(got, expected, rtol=3e-5, atol=1e-9)
    # Deterministic: the same bits on a second run.
    assert torch.equal(got, swr.action_future_scores(q, k, lse, alpha, visible=vis))


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
@pytest.mark.parametrize("d", [64, 128])
def test_scores_grid_of_two_to_three_blocks_per_sm(g, dtype, d):
    # About 2.5 blocks of 8 warps per SM (one key tile of 8 * NT keys per
    # block, as at cosmos3-edge with B 2): two waves at the default
    # instance's registers, one at the instance compiled for three blocks an
    # SM, which the launcher takes at d = 128 (on a card where the default
    # fits two, as on the H100 and H200); at d = 64 the default one. The
    # scores must be the materialised ones, the same bits twice, and the same
    # bits as each sample scored alone (half the grid: one wave, the default
    # instance), since both instances run the same arithmetic.
    sms = torch.cuda.get_device_properties(CUDA).multi_processor_count
    B, F, Nkv = 2, 8, 8
    tile = 32 if d <= 64 else 16  # keys per block at this head dim (one round)
    tiles = -(-5 * sms // (2 * B * F))  # ceil(2.5 * sms / (B * F))
    inp = scoring_inputs(g, B=B, Nh=16, Nkv=Nkv, H=32, d=d, F=F, Ns=tiles * tile - 5, obs=9,
                         dtype=dtype, with_visible=True)
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
        got = scores_cuda(inp)
    kernels = [e.key for e in prof.key_averages() if "scores_mma_kernel" in e.key]
    assert len(kernels) == 1, kernels
    assert (", 256, 3>" in kernels[0]) == (d == 128), kernels[0]
    torch.testing.assert_close(got, materialised_scores64(inp).float(), rtol=2e-5, atol=1e-8)
    assert torch.equal(got, scores_cuda(inp))
    for b in range(B):
        one = {k: (v[b:b + 1] if k in ("q_act", "k_fut", "lse") else v) for k, v in inp.items()}
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CUDA]) as prof:
            alone = scores_cuda(one)
        assert all(", 256, 3>" not in e.key for e in prof.key_averages() if "scores_mma_kernel" in e.key)
        assert torch.equal(alone, got[b:b + 1])


def on_a_busy_side_stream(fn, *tensors):
    """``fn(*copies)`` run on a new stream whose copies of ``tensors`` land
    only after a long sleep on that stream, in buffers that hold NaN (or -1)
    until then. A kernel launched on the current stream reads the copies; one
    launched on another stream (the default one, idle) would run during the
    sleep and read the poison. Returns fn's result, synchronised."""
    # On the device first: a copy from pageable host memory would wait for the sleep.
    on_device = [t.to(CUDA) for t in tensors]
    bufs = [torch.full_like(t, float("nan") if t.is_floating_point() else -1) for t in on_device]
    side = torch.cuda.Stream()
    side.wait_stream(torch.cuda.current_stream())  # the inputs and the poison are written first
    with torch.cuda.stream(side):
        torch.cuda._sleep(100_000_000)  # about 60 ms of cycles: far longer than the launches take
        for b, t in zip(bufs, on_device):
            b.copy_(t)  # device to device: queued behind the sleep, the host does not wait
        out = fn(*bufs)
    side.synchronize()
    return out


def test_scores_on_a_side_stream(g):
    inp = scoring_inputs(g, B=2, Nh=8, Nkv=2, H=8, d=128, F=4, Ns=200, dtype=torch.bfloat16)
    expected = scores_cuda(inp)
    got = on_a_busy_side_stream(swr.action_future_scores, inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"])
    assert torch.equal(got.cpu(), expected)


# --------------------------------------------------------------------------
# layer_quality
# --------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("shape", [(2, 28, 8, 340), (3, 5, 1, 97), (1, 4, 16, 4096), (2, 3, 5, 1)])
def test_layer_quality_vs_reference(g, dtype, shape):
    s = (torch.rand(*shape, generator=g) ** 4).to(dtype)
    s[0, 0, 0] = 0  # a frame without mass
    if shape[1] > 2:
        s[-1, 2, :, :3] = float("nan")
        s[-1, 1, 0, 0] = float("inf")
        s[0, 1, -1, -1] = -3.0
    on_device = s.to(CUDA)
    poison_for_outputs(CUDA, *[4 * shape[0] * shape[1]] * 3)  # after the input's copy: left for R, E and Q
    got = swr.layer_quality(on_device)
    for a, e in zip(got, ref.layer_quality(s)):
        assert a.dtype == torch.float32 and a.shape == shape[:2]
        torch.testing.assert_close(a.cpu(), e, rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------
# select_tokens: identical indices
# --------------------------------------------------------------------------

def select_both(scores, **kw):
    on_device = scores.to(CUDA)
    # After the input's copy, so that the poisoned block is left for the output (allocated first).
    poison_allocator(8 * scores.shape[0] * scores.shape[2] * (kw["core"] + kw["anchors"]))
    got = swr.select_tokens(on_device, **kw).cpu()
    expected = ref.select_tokens(scores.cpu(), **kw)
    return got, expected


def check_rows(sel, Ns, kept):
    assert sel.dtype == torch.int64 and sel.shape[-1] == kept
    assert ((sel >= 0) & (sel < Ns)).all()
    assert (sel[..., 1:] > sel[..., :-1]).all()


@pytest.mark.parametrize("shape,core,anchors,k_layer", [
    ((2, 28, 8, 340), 80, 104, 6),    # Cosmos3-Edge-like chunk
    ((2, 36, 8, 360), 80, 104, 6),    # Cosmos3-Nano-like
    ((1, 30, 2, 98), 19, 12, 6),      # FastWAM-like
    ((4, 64, 16, 4096), 300, 200, 6),  # the largest L, F, Ns covered
    ((16, 8, 4, 512), 60, 40, 6),      # the largest B
    ((3, 20, 5, 131), 17, 9, 25),     # K_layer > L, L > 16 (cascaded layer sums)
    ((2, 7, 3, 50), 0, 20, 2),        # anchors only
    ((2, 7, 3, 50), 16, 0, 2),        # cores only
    ((1, 3, 4, 12), 5, 7, 1),         # core + anchors == Ns
    ((2, 4, 1, 1), 0, 1, 6),          # Ns == 1
])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_select_identical_to_reference(g, shape, core, anchors, k_layer, dtype):
    if shape[0] * shape[1] * shape[2] * shape[3] > 10**7 and dtype != torch.float32:
        pytest.skip("the largest shape once is enough")
    s = (torch.rand(*shape, generator=g) ** 3 * 1e-2).to(dtype)
    got, expected = select_both(s, core=core, anchors=anchors, informative_layers=k_layer)
    check_rows(got, shape[3], core + anchors)
    assert torch.equal(got, expected)


@pytest.mark.parametrize("lam", [0.0, 0.5, 1.0, 3.0])
def test_select_adversarial(g, lam):
    # Ns = 64 on purpose: torch's CPU sum over an outer dim adds the last
    # (columns mod 16 or 32, by CPU vector width) columns in another order, so
    # the *reference* can give two identical score columns keys an ulp apart
    # and then break their tie by that ulp (see the report / DESIGN notes).
    # With no tail columns its float64 sums are the same for every position.
    B, L, F, Ns = 2, 6, 4, 64
    kw = dict(core=9, anchors=11, informative_layers=3, cv_penalty=lam)
    cases = {
        "random": torch.rand(B, L, F, Ns, generator=g),
        # columns from 3 patterns: exact ties everywhere
        "patterns": torch.rand(B, L, F, 3, generator=g)[..., torch.randint(0, 3, (Ns,), generator=g)],
        # multiples of 1/4: exact sums
        "levels": torch.randint(0, 3, (B, L, F, Ns), generator=g).float() / 4,
        "all-zero": torch.zeros(B, L, F, Ns),
        "all-equal": torch.full((B, L, F, Ns), 0.01),
        "sparse": torch.rand(B, L, F, Ns, generator=g) * (torch.rand(B, L, F, Ns, generator=g) > 0.9),
        # the same score in every frame: CV = 0 exactly
        "frame-constant": torch.rand(B, L, 1, Ns, generator=g).expand(B, L, F, Ns).contiguous(),
    }
    corrupt = torch.rand(B, L, F, Ns, generator=g)
    specials = torch.tensor([float("nan"), float("inf"), -float("inf"), -1.0, 0.0, 1e30])
    mask = torch.rand(B, L, F, Ns, generator=g) < 0.2
    corrupt[mask] = specials[torch.randint(0, len(specials), (int(mask.sum()),), generator=g)]
    cases["corrupt"] = corrupt
    cases["all-nan"] = torch.full((B, L, F, Ns), float("nan"))
    for name, s in cases.items():
        got, expected = select_both(s, **kw)
        check_rows(got, Ns, kw["core"] + kw["anchors"])
        assert torch.equal(got, expected), name
    # Ties go to the smaller index: all-zero keeps the first positions.
    got, _ = select_both(torch.zeros(1, 2, 3, 30), core=4, anchors=5, informative_layers=2)
    assert torch.equal(got, torch.arange(9).expand(1, 3, 9))


@pytest.mark.parametrize("fill", [True, False])
def test_select_when_the_cores_fill_the_pool_or_not(g, fill):
    """The anchors are ranked among the free positions (in no core set), of
    which there are at least Ks. Where the cores fill the pool there are
    exactly Ks, and every one is an anchor (the case at cosmos3-edge); here
    built on purpose: frame f prefers block f of the positions, so the pool is
    the first three blocks and the three frames' cores cover it."""
    B, L, F, Ns, Kc, Ks = 2, 5, 3, 40, 10, 10
    s = torch.rand(B, L, F, Ns, generator=g) * 1e-3
    for f in range(F):
        s[:, :, f, 10 * f:10 * f + 10] += 1.0 + torch.rand(B, L, 10, generator=g)
    core = Kc if fill else 4  # 3 x 4 cores leave 18 of the 30 pool positions free too
    got, expected = select_both(s, core=core, anchors=Ks, informative_layers=3)
    check_rows(got, Ns, core + Ks)
    assert torch.equal(got, expected)
    if fill:  # each frame keeps its block and the 10 positions outside the pool
        want = torch.stack([torch.cat([torch.arange(10 * f, 10 * f + 10), torch.arange(30, 40)])
                            for f in range(F)])
        assert torch.equal(got.cpu(), want.expand(B, F, Kc + Ks))


def test_select_matches_cpu_kernel_on_random_scores(g):
    s = torch.rand(4, 28, 8, 340, generator=g) ** 2
    kw = dict(core=80, anchors=104)
    assert torch.equal(swr.select_tokens(s.to(CUDA), **kw).cpu(), swr.select_tokens(s, **kw))


def test_select_is_deterministic_and_strided_input_ok(g):
    s = torch.rand(3, 12, 8, 300, generator=g)
    a = swr.select_tokens(s.to(CUDA), core=50, anchors=40)
    b = swr.select_tokens(s.to(CUDA).transpose(2, 3).contiguous().transpose(2, 3), core=50, anchors=40)
    assert torch.equal(a, b)
    assert torch.equal(a, swr.select_tokens(s.to(CUDA), core=50, anchors=40))


# Shapes at the edges of the kernels' work splits (few positions, one layer
# or frame, more frames than warps, budgets of 0 or Ns) and at the largest
# covered L, F, Ns.
@pytest.mark.parametrize("shape,core,anchors,k_layer", [
    ((3, 1, 1, 97), 10, 7, 6),           # L = F = 1
    ((2, 5, 3, 5), 2, 2, 2),             # Ns < 8
    ((2, 3, 2, 9), 4, 3, 1),             # Ns = 9
    ((2, 17, 9, 131), 11, 13, 9),        # F = 9
    ((1, 40, 16, 601), 37, 41, 20),      # F = 16, Ns > 512
    ((2, 6, 5, 128), 40, 50, 4),         # the most positions in 4 register slots
    ((2, 6, 5, 129), 40, 50, 4),         # the fewest in 12
    ((2, 6, 5, 384), 100, 120, 4),       # the most in 12
    ((2, 6, 5, 385), 100, 120, 4),       # the fewest in 16
    ((2, 6, 5, 512), 150, 200, 4),       # the most positions ranked in registers
    ((2, 6, 5, 513), 150, 200, 4),       # the fewest ranked from memory
    ((3, 4, 3, 32), 9, 10, 2),           # one register slot per lane, all used
    ((3, 4, 3, 33), 9, 10, 2),           # a second slot with one position
    ((2, 33, 12, 250), 0, 250, 6),       # core = 0, anchors = Ns
    ((2, 33, 12, 250), 250, 0, 33),      # anchors = 0, core = Ns, all layers
    ((2, 6, 7, 97), 0, 0, 3),            # nothing kept
    ((1, 64, 16, 4096), 1000, 3096, 64),  # largest L, F, Ns; core + anchors == Ns
    ((1, 64, 16, 4096), 300, 200, 6),
])
def test_select_work_split_edges(g, shape, core, anchors, k_layer):
    s = (torch.rand(*shape, generator=g) ** 3 * 1e-2)
    got, expected = select_both(s, core=core, anchors=anchors, informative_layers=k_layer)
    check_rows(got, shape[3], core + anchors)
    assert torch.equal(got, expected)


# The selection kernels stage their inputs in shared memory where they fit and
# fall back to global memory where they do not (values: fewer positions per
# block; rank_kernel: each per-sample array past the limit lives in the global
# workspace, largest dropped first). Shapes past each limit on an H100
# (227 KiB per block); rank_kernel needs Ns * (9 F + 19) bytes to stage all.
@pytest.mark.parametrize("shape,core,anchors", [
    ((1, 3, 16, 10000), 900, 1100),  # V keys and core flags in global memory
    ((1, 2, 2, 14000), 500, 700),    # ... and the anchor keys
    ((1, 2, 1, 30000), 900, 700),    # ... and the max_f V keys: only the flags staged
    ((1, 1, 1, 80000), 3000, 2000),  # nothing staged
    ((1, 1000, 2, 50), 10, 10),      # the values tile holds 32 positions, not 64
    ((1, 2, 64, 500), 100, 150),     # keys in registers, V keys in global memory
])
def test_select_past_shared_memory_staging(g, shape, core, anchors):
    s = torch.rand(*shape, generator=g) ** 3
    got, expected = select_both(s, core=core, anchors=anchors, informative_layers=6)
    check_rows(got, shape[3], core + anchors)
    assert torch.equal(got, expected)


def test_select_with_programmatic_launch_off():
    # SPARSE_WAM_RT_PDL=0 (read once per process, hence a fresh interpreter)
    # launches the selection kernels one after the other; the result must not change.
    code = (
        "import torch, sparse_wam_rt as swr\n"
        "g = torch.Generator().manual_seed(7)\n"
        "s = torch.rand(2, 28, 8, 340, generator=g) ** 3\n"
        "kw = dict(core=80, anchors=104, informative_layers=6)\n"
        "got = swr.select_tokens(s.cuda(), **kw).cpu()\n"
        "assert torch.equal(got, swr.select_tokens(s, **kw)), 'differs from the CPU kernel'\n"
        "print('ok')\n")
    env = dict(os.environ, SPARSE_WAM_RT_PDL="0")
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.strip() == "ok", run.stderr[-2000:]


def test_select_at_every_range_limit_vs_cpu_kernel(g):
    # B = 16, L = 64, F = 16, Ns = 4096 at once; the CPU kernel matches the
    # reference bit for bit.
    s = (torch.rand(16, 64, 16, 4096, generator=g) ** 3).to(torch.bfloat16)
    kw = dict(core=700, anchors=900, informative_layers=6, cv_penalty=0.7)
    on_device = s.to(CUDA)
    poison_allocator(8 * 16 * 16 * 1600)  # after the input's copy: left for the output
    got = swr.select_tokens(on_device, **kw).cpu()
    check_rows(got, 4096, 1600)
    assert torch.equal(got, swr.select_tokens(s, **kw))
    Rg, Eg, Qg = (t.cpu() for t in swr.layer_quality(s[:2].to(CUDA)))
    for a, e in zip((Rg, Eg, Qg), swr.layer_quality(s[:2])):
        torch.testing.assert_close(a, e, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("shape", [(2, 3, 17, 50), (1, 2, 40, 33)])
def test_layer_quality_more_frames_than_warps(g, shape):
    s = torch.rand(*shape, generator=g) ** 4
    on_device = s.to(CUDA)
    poison_for_outputs(CUDA, *[4 * shape[0] * shape[1]] * 3)  # after the input's copy: left for R, E and Q
    for a, e in zip(swr.layer_quality(on_device), ref.layer_quality(s)):
        torch.testing.assert_close(a.cpu(), e, rtol=1e-6, atol=1e-7)


def test_select_and_quality_on_a_side_stream(g):
    s = torch.rand(2, 28, 8, 340, generator=g) ** 2
    got = on_a_busy_side_stream(lambda x: swr.select_tokens(x, core=80, anchors=104), s)
    assert torch.equal(got.cpu(), ref.select_tokens(s, core=80, anchors=104))
    for a, e in zip(on_a_busy_side_stream(swr.layer_quality, s), ref.layer_quality(s)):
        torch.testing.assert_close(a.cpu(), e, rtol=1e-6, atol=1e-7)


# --------------------------------------------------------------------------
# pack_tokens / scatter_merge
# --------------------------------------------------------------------------

def rows_perm(g, B, N, M):
    return torch.stack([torch.randperm(N, generator=g)[:M] for _ in range(B)])


def both_merges(fresh, cached, idx, *, raw=False):
    """The merge of ``fresh`` into ``cached`` at ``idx`` both ways: as a new
    tensor (``cached`` must stay as it was) and written in place into a copy
    of ``cached``. ``raw``: through torch.ops, without the Python checks."""
    merge, merge_ = ((torch.ops.sparse_wam_rt.scatter_merge, torch.ops.sparse_wam_rt.scatter_merge_) if raw
                     else (swr.scatter_merge, swr.scatter_merge_))
    before = cached.clone()
    poison_allocator(cached.numel() * cached.element_size())
    merged = merge(fresh, cached, idx)
    assert torch.equal(cached, before), "scatter_merge must not modify cached"
    assert merged.is_contiguous()
    in_place = cached.clone()
    merge_(fresh, in_place, idx)
    return merged, in_place


@pytest.mark.parametrize("dtype", FLOATS)
@pytest.mark.parametrize("D", [3072, 8, 7, 1, 130])
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
def test_pack_merge_vs_reference(g, dtype, D, index_dtype):
    B, N, M = 2, 301, 181
    x = torch.randn(B, N, D, generator=g).to(dtype)
    idx = rows_perm(g, B, N, M).to(index_dtype)
    x_dev, idx_dev = x.to(CUDA), idx.to(CUDA)
    poison_allocator(B * M * D * x.element_size())  # after the inputs' copies: left for the output
    packed = swr.pack_tokens(x_dev, idx_dev)
    assert torch.equal(packed.cpu(), ref.pack_tokens(x, idx.long()))
    fresh = torch.randn(B, M, D, generator=g).to(dtype)
    for merged in both_merges(fresh.to(CUDA), x.to(CUDA), idx.to(CUDA)):
        assert torch.equal(merged.cpu(), ref.scatter_merge(fresh, x, idx.long()))


def test_pack_merge_strided_and_misaligned(g):
    B, N, M, D = 3, 120, 50, 64
    idx = rows_perm(g, B, N, M)
    padded = torch.randn(N, B, D + 8, generator=g).to(torch.bfloat16).to(CUDA)
    odd = torch.randn(N, B, D + 1, generator=g).to(torch.bfloat16).to(CUDA)
    views = ((padded, lambda t: t[..., :D].transpose(0, 1)),  # strided batch and rows, 16-byte multiples
             (odd, lambda t: t[..., 1:].transpose(0, 1)))     # rows and base 2 bytes off 16-byte alignment
    for storage, make_view in views:
        view = make_view(storage)
        assert not view.is_contiguous()
        got = swr.pack_tokens(view, idx.to(CUDA))
        assert torch.equal(got, ref.pack_tokens(view, idx.to(CUDA)))
        fresh = torch.randn(B, M, D, generator=g).to(torch.bfloat16).to(CUDA)
        fresh_view = torch.cat([fresh, fresh[..., :1]], -1)[..., :D]  # strided packed too
        want = ref.scatter_merge(fresh_view, view, idx.to(CUDA))
        merged = swr.scatter_merge(fresh_view, view, idx.to(CUDA))
        assert torch.equal(merged, want)
        # In place into the strided view itself: its rows change, nothing around them.
        base = storage.clone()
        target = make_view(base)
        swr.scatter_merge_(fresh_view, target, idx.to(CUDA))
        assert torch.equal(target, want)
        untouched = torch.ones_like(storage, dtype=torch.bool)
        make_view(untouched).fill_(False)
        assert torch.equal(base[untouched], storage[untouched])


# (dtype, D) -> the copy path packing.cu's copy_plan picks when the call has at
# least 8 rows per SM ("many"); with fewer rows ("few") rows of more than 4
# 16-byte vectors per lane are cut into K = 4 segments instead. R = row units.
COPY_PATH_CASES = [
    (torch.bfloat16, 8),     # 16 B units, R 1: K 2, lanes 1..31 idle
    (torch.bfloat16, 72),    # R 9: K 2, partial segment
    (torch.bfloat16, 512),   # R 64: K 2, full
    (torch.float16, 1000),   # R 125: K 4, partial
    (torch.bfloat16, 1024),  # R 128: K 4, full
    (torch.float32, 1000),   # R 250: K 8, partial
    (torch.bfloat16, 2048),  # R 256: K 8, full
    (torch.bfloat16, 2056),  # R 257: K 12, partial
    (torch.bfloat16, 3072),  # R 384: K 12, full (the benchmark's rows)
    (torch.float16, 3080),   # R 385: K 16, partial
    (torch.bfloat16, 4096),  # R 512: K 16, full
    (torch.bfloat16, 4104),  # R 513: 3 segments of K 8 (256 + 256 + 1)
    (torch.float32, 2052),   # R 513, float32
    (torch.bfloat16, 3071),  # 2-byte units, R 3071: 12 segments of K 8
    (torch.float16, 7),      # 2-byte units, R 7
    (torch.bfloat16, 12),    # 8-byte units (24-byte rows)
    (torch.float32, 6),      # 8-byte units
    (torch.float32, 3),      # 4-byte units
    (torch.float32, 1),      # one 4-byte unit per row
    (torch.bfloat16, 1),     # one 2-byte unit per row
]


def _copy_path_sizes(rows):
    if rows == "many":  # B*M and B*N >= 8 * SMs: one segment per row up to 16 vectors a lane
        sms = torch.cuda.get_device_properties(CUDA).multi_processor_count
        M = 4 * sms + 5
        return 2, M + 37, M
    return 1, 20, 7  # few rows: K = 4 segments for rows of more than 4 vectors a lane


@pytest.mark.parametrize("rows", ["many", "few"])
@pytest.mark.parametrize("dtype,D", COPY_PATH_CASES)
def test_pack_merge_every_copy_path(g, dtype, D, rows):
    B, N, M = _copy_path_sizes(rows)
    x = torch.randn(B, N, D, generator=g).to(dtype).to(CUDA)
    fresh = torch.randn(B, M, D, generator=g).to(dtype).to(CUDA)
    for index_dtype in (torch.int64, torch.int32):
        idx = rows_perm(g, B, N, M).to(index_dtype).to(CUDA)
        poison_allocator(B * M * D * x.element_size())
        packed = swr.pack_tokens(x, idx)
        assert torch.equal(packed, ref.pack_tokens(x, idx.long()))
        for merged in both_merges(fresh, x, idx):
            assert torch.equal(merged, ref.scatter_merge(fresh, x, idx.long()))


@pytest.mark.parametrize("B,N,M", [(1, 1, 1), (3, 1, 1), (2, 5, 5), (2, 9, 0), (1, 2000, 2000), (2, 2, 1)])
@pytest.mark.parametrize("dtype,D", [(torch.bfloat16, 3072), (torch.bfloat16, 72), (torch.float16, 3),
                                     (torch.float32, 1)])
def test_pack_merge_edge_sizes(g, B, N, M, dtype, D):
    x = torch.randn(B, N, D, generator=g).to(dtype).to(CUDA)
    idx = rows_perm(g, B, N, M).to(CUDA)
    poison_allocator(B * M * D * x.element_size())
    packed = swr.pack_tokens(x, idx)
    assert packed.shape == (B, M, D)
    assert torch.equal(packed, ref.pack_tokens(x, idx))
    fresh = torch.randn(B, M, D, generator=g).to(dtype).to(CUDA)
    for merged in both_merges(fresh, x, idx):
        assert torch.equal(merged, ref.scatter_merge(fresh, x, idx))
    for merged in both_merges(packed, x, idx):
        assert torch.equal(merged, x)  # round trip


@pytest.mark.parametrize("rows", ["many", "few"])
def test_pack_merge_strided_wide_rows(g, rows):
    # 16-byte-multiple strides on the K = 12 path (many) and its K = 4 segments (few).
    B, N, M = _copy_path_sizes(rows)
    D = 3072
    idx = rows_perm(g, B, N, M).to(CUDA)
    padded = torch.randn(N, B, D + 8, generator=g).to(torch.bfloat16).to(CUDA)
    view = padded[..., 8:].transpose(0, 1)  # strided batch and rows, base 16 bytes in
    assert not view.is_contiguous()
    poison_allocator(B * M * D * 2)
    assert torch.equal(swr.pack_tokens(view, idx), ref.pack_tokens(view, idx))
    fresh = torch.randn(B, M, D + 8, generator=g).to(torch.bfloat16).to(CUDA)[..., :D]
    want = ref.scatter_merge(fresh, view, idx)
    poison_allocator(B * N * D * 2)
    assert torch.equal(swr.scatter_merge(fresh, view, idx), want)
    base = padded.clone()
    target = base[..., 8:].transpose(0, 1)
    swr.scatter_merge_(fresh, target, idx)
    assert torch.equal(target, want) and torch.equal(base[..., :8], padded[..., :8])


@pytest.mark.parametrize("D", [3072, 4104, 7])
def test_out_of_range_indices_on_wide_rows(g, D):
    # Zero rows from pack and kept cached rows from merge on the wide-row paths.
    for B, N, M in ((1, 20, 7), _copy_path_sizes("many")):
        x = torch.randn(B, N, D, generator=g).to(torch.bfloat16).to(CUDA)
        idx = rows_perm(g, B, N, M).to(CUDA)
        idx[0, 0], idx[-1, -1] = N + 3, -1
        ok = (idx >= 0) & (idx < N)
        poison_allocator(B * M * D * 2)
        packed = torch.ops.sparse_wam_rt.pack_tokens(x, idx)
        bs = torch.arange(B, device=CUDA)[:, None].expand_as(idx)
        assert torch.equal(packed[ok], x[bs[ok], idx[ok]])
        assert (packed[~ok] == 0).all()
        fresh = torch.randn(B, M, D, generator=g).to(torch.bfloat16).to(CUDA)
        expect = x.clone()
        expect[bs[ok], idx[ok]] = fresh[ok]
        for merged in both_merges(fresh, x, idx, raw=True):
            assert torch.equal(merged, expect)


def test_out_of_range_indices_are_skipped_not_touched(g):
    # Direct torch.ops calls bypass the Python range check: the kernels must not
    # read or write out of bounds (compute-sanitizer checks this in gpu_check.sh).
    x = torch.randn(2, 10, 16, generator=g).to(CUDA)
    idx = torch.tensor([[0, 12, -1, 3], [9, 10, 2, -7]], device=CUDA)
    poison_allocator(2 * 4 * 16 * 4)  # the zero rows must be written, not found
    packed = torch.ops.sparse_wam_rt.pack_tokens(x, idx)
    ok = (idx >= 0) & (idx < 10)
    assert torch.equal(packed[ok], x[torch.arange(2, device=CUDA)[:, None].expand_as(idx)[ok], idx[ok]])
    assert (packed[~ok] == 0).all()
    fresh = torch.randn(2, 4, 16, generator=g).to(CUDA)
    expect = x.clone()
    for b in range(2):
        for m in range(4):
            n = int(idx[b, m])
            if 0 <= n < 10:
                expect[b, n] = fresh[b, m]
    for merged in both_merges(fresh, x, idx, raw=True):
        assert torch.equal(merged, expect)


def test_merge_repeated_index_is_deterministic(g):
    # Not allowed through the wrapper; through torch.ops the last m wins, always.
    x = torch.randn(1, 8, 32, generator=g).to(CUDA)
    fresh = torch.randn(1, 3, 32, generator=g).to(CUDA)
    idx = torch.tensor([[5, 5, 1]], device=CUDA)
    keep = [n for n in range(8) if n not in (1, 5)]
    for _ in range(3):
        poison_allocator(8 * 32 * 4)
        merged = torch.ops.sparse_wam_rt.scatter_merge(fresh, x, idx)
        assert torch.equal(merged[0, 5], fresh[0, 1]) and torch.equal(merged[0, 1], fresh[0, 2])
        assert torch.equal(merged[0, keep], x[0, keep])  # every other row: cached
    # In place, the repeated target's row is unspecified (the writes race);
    # every other row is still right.
    in_place = x.clone()
    torch.ops.sparse_wam_rt.scatter_merge_(fresh, in_place, idx)
    assert torch.equal(in_place[0, 1], fresh[0, 2])
    assert torch.equal(in_place[0, keep], x[0, keep])


# --------------------------------------------------------------------------
# CUDA graphs
# --------------------------------------------------------------------------

def test_cuda_graph_capture_and_replay(g):
    B, Nh, Nkv, H, d, F, Ns, L = 2, 16, 8, 32, 128, 8, 340, 3
    core, anchors = 80, 104
    M = F * (core + anchors)

    def make_inputs():
        inp = scoring_inputs(g, B=B, Nh=Nh, Nkv=Nkv, H=H, d=d, F=F, Ns=Ns, obs=Ns, dtype=torch.bfloat16)
        lat = torch.randn(B, F * Ns, 48, generator=g).to(torch.bfloat16)
        vel = torch.randn(B, M, 48, generator=g).to(torch.bfloat16)
        return dict(q=inp["q_act"].to(CUDA), k=inp["k_fut"].to(CUDA), lse=inp["lse"].to(CUDA),
                    alpha=inp["alpha"].to(CUDA), lat=lat.to(CUDA), vel=vel.to(CUDA))

    def step(t):
        scores = torch.stack([swr.action_future_scores(t["q"], t["k"] * (1 + 0.1 * l), t["lse"], t["alpha"])
                              for l in range(L)], 1)
        sel = swr.select_tokens(scores, core=core, anchors=anchors)
        flat = (sel + torch.arange(F, device=CUDA)[None, :, None] * Ns).reshape(B, M)
        packed = swr.pack_tokens(t["lat"], flat, check_index=False)
        merged = swr.scatter_merge(t["vel"], t["lat"], flat, check_index=False)
        in_place = swr.scatter_merge_(t["vel"], t["lat"].clone(), flat, check_index=False)
        return (scores, sel, packed, merged, in_place, *swr.layer_quality(scores))

    static = make_inputs()
    s = torch.cuda.Stream()
    s.wait_stream(torch.cuda.current_stream())
    with torch.cuda.stream(s):
        for _ in range(2):
            step(static)  # warm-up outside the graph
    torch.cuda.current_stream().wait_stream(s)
    graph = torch.cuda.CUDAGraph()
    with torch.cuda.graph(graph):
        outs = step(static)
    for trial in range(3):
        fresh = make_inputs()
        for k_, v in fresh.items():
            static[k_].copy_(v)
        for o in outs:  # poison the static outputs
            o.fill_(float("nan") if o.is_floating_point() else -1)
        graph.replay()
        torch.cuda.synchronize()
        eager = step(fresh)
        names = ("scores", "select", "pack", "merge", "merge in place", "quality R", "quality E", "quality Q")
        assert len(outs) == len(names)
        for name, a, e in zip(names, outs, eager):
            assert torch.equal(a, e), f"{name} differs after replay {trial}"
