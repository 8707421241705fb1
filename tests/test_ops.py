"""Every op against its PyTorch reference (and the scores against a float64
oracle), on the CPU kernels and, where present, the CUDA kernels."""

import math

import pytest
import torch

import sparse_wam_rt as swr
from sparse_wam_rt import reference as ref

from helpers import materialised_scores64, poison_allocator, poison_for_outputs, scoring_inputs, to

FLOAT_DTYPES = [torch.float32, torch.float16, torch.bfloat16]


# --------------------------------------------------------------------------
# query_weights
# --------------------------------------------------------------------------

@pytest.mark.parametrize("G,expected", [
    (1, [1.0]),
    (2, [0.5, 0.5]),
    (3, [1 / 3] * 3),
    (4, [1 / 6, 2 / 6, 2 / 6, 1 / 6]),
    (6, [1 / 10, 2 / 10, 2 / 10, 2 / 10, 2 / 10, 1 / 10]),
    (16, [1 / 24] * 4 + [1 / 12] * 8 + [1 / 24] * 4),
])
def test_query_weights_central(G, expected):
    w = swr.query_weights(G)
    assert w.dtype == torch.float32 and w.shape == (G,)
    torch.testing.assert_close(w, torch.tensor(expected), rtol=1e-6, atol=0)


def test_query_weights_uniform_and_errors():
    torch.testing.assert_close(swr.query_weights(5, "uniform"), torch.full((5,), 0.2))
    with pytest.raises(ValueError, match="group_size"):
        swr.query_weights(0)
    with pytest.raises(ValueError, match="kind"):
        swr.query_weights(4, "gaussian")


# --------------------------------------------------------------------------
# action_future_scores
# --------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("Nh,Nkv", [(4, 4), (4, 2), (8, 2)])
@pytest.mark.parametrize("with_visible", [False, True])
def test_scores_match_reference(device, gen, dtype, Nh, Nkv, with_visible):
    inp = scoring_inputs(gen, B=2, Nh=Nh, Nkv=Nkv, H=8, d=72, F=4, Ns=97, dtype=dtype,
                         with_visible=with_visible)
    args = (inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"])
    expected = ref.action_future_scores(*args, visible=inp["visible"])
    dev = to(inp, device)
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"],
                                   visible=dev["visible"])
    assert got.dtype == torch.float32 and got.shape == (2, 4, 97) and got.device.type == device.type
    torch.testing.assert_close(got.cpu(), expected, rtol=2e-5, atol=1e-7)


def test_scores_match_float64_materialised_attention(device, gen):
    inp = scoring_inputs(gen, B=3, Nh=6, Nkv=3, H=12, d=40, F=3, Ns=31, with_visible=True)
    oracle = materialised_scores64(inp).float()
    dev = to(inp, device)
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"],
                                   visible=dev["visible"])
    torch.testing.assert_close(got.cpu(), oracle, rtol=1e-5, atol=1e-8)


def test_scores_are_mass_below_one_when_lse_covers_observation_keys(device, gen):
    # Sharpen the logits so that a sizeable share of mass sits on the future keys.
    inp = scoring_inputs(gen, B=2, Nh=4, Nkv=4, H=8, d=16, F=2, Ns=50, obs=20)
    dev = to(inp, device)
    s = swr.action_future_scores(dev["q_act"] * 3, dev["k_fut"], dev["lse"] * 0 +
                                 torch.logsumexp(inp["logits"] * 3, -1).float().to(device),
                                 dev["alpha"]).cpu()
    per_frame = s.sum(-1)
    assert (per_frame <= 1 + 1e-5).all()
    assert (per_frame > 0.01).all()
    # ... and strictly below 1: the observation and action keys hold mass too.
    assert (per_frame < 0.999).all()


def test_scores_custom_scale_and_strided_inputs(device, gen):
    inp = scoring_inputs(gen, B=2, Nh=4, Nkv=2, H=4, d=24, F=2, Ns=17)
    # q/k as they often arrive: (B, L, heads, d) storage viewed as (B, heads, L, d).
    q = inp["q_act"].transpose(1, 2).contiguous().transpose(1, 2)
    k = inp["k_fut"].transpose(1, 2).contiguous().transpose(1, 2)
    assert not q.is_contiguous() and not k.is_contiguous()
    expected = ref.action_future_scores(q, k, inp["lse"], inp["alpha"], scale=0.3)
    got = swr.action_future_scores(q.to(device), k.to(device), inp["lse"].to(device),
                                   inp["alpha"].to(device), scale=0.3)
    torch.testing.assert_close(got.cpu(), expected, rtol=2e-5, atol=1e-7)


def test_scores_only_own_frame_group_counts(device, gen):
    # Keys of frame 1 made huge: frame 0's scores must not change (frame 0's
    # queries only ever score frame 0), frame 1's must.
    inp = scoring_inputs(gen, B=1, Nh=2, Nkv=2, H=4, d=8, F=2, Ns=5)
    args = [inp["q_act"], inp["k_fut"].clone(), inp["lse"], inp["alpha"]]
    base = swr.action_future_scores(*[a.to(device) for a in args]).cpu()
    args[1][:, :, 5:] *= 3
    moved = swr.action_future_scores(*[a.to(device) for a in args]).cpu()
    torch.testing.assert_close(moved[:, 0], base[:, 0])
    assert not torch.allclose(moved[:, 1], base[:, 1])


def test_scores_fully_masked_rows_give_zero(device, gen):
    inp = scoring_inputs(gen, B=1, Nh=2, Nkv=1, H=4, d=8, F=2, Ns=6)
    visible = torch.ones(4, 12, dtype=torch.bool)
    visible[:, 6:] = False  # nobody sees frame 1
    dev = to(dict(inp, visible=visible), device)
    poison_allocator(4 * 1 * 2 * 6, device)  # the zeros must be written, not found
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"],
                                   visible=dev["visible"]).cpu()
    assert (got[:, 1] == 0).all() and (got[:, 0] > 0).all()


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("d,Ns", [(1, 1), (3, 67), (13, 5), (100, 130)])
def test_scores_odd_head_dims_and_tile_edges(device, gen, dtype, d, Ns):
    # Head dims off the 8-wide vectors and key counts off the 4-key passes,
    # the 8-wide exp groups and the 64-key tiles.
    inp = scoring_inputs(gen, B=2, Nh=4, Nkv=2, H=6, d=d, F=3, Ns=Ns, obs=3, dtype=dtype,
                         with_visible=True)
    expected = ref.action_future_scores(inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"],
                                        visible=inp["visible"])
    dev = to(inp, device)
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"],
                                   visible=dev["visible"])
    torch.testing.assert_close(got.cpu(), expected, rtol=2e-5, atol=1e-7)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_scores_keys_with_padded_rows_or_a_strided_head_dim(device, gen, dtype):
    inp = scoring_inputs(gen, B=2, Nh=4, Nkv=2, H=4, d=20, F=2, Ns=37, dtype=dtype)
    k = inp["k_fut"]
    padded = torch.randn(*k.shape[:3], 27, generator=gen).to(dtype)
    padded[..., :20] = k  # rows 27 apart, unit stride along d: read in place
    stepped = torch.randn(*k.shape[:3], 40, generator=gen).to(dtype)
    stepped[..., ::2] = k  # stride 2 along d: copied first
    expected = ref.action_future_scores(inp["q_act"], k, inp["lse"], inp["alpha"])
    dev = to(inp, device)
    for view in (padded[..., :20], stepped[..., ::2]):
        view = view.to(device)
        poison_allocator(4 * 2 * 2 * 37, device)  # not the last view's freed, correct output
        got = swr.action_future_scores(dev["q_act"], view, dev["lse"], dev["alpha"])
        torch.testing.assert_close(got.cpu(), expected, rtol=2e-5, atol=1e-7)


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
def test_a_visible_infinite_key_scores_zero_as_in_the_reference(device, gen, dtype):
    # Every query of kv head 0 gives the key a -inf logit: its probability is 0,
    # and no 0 * -inf (a padding row, a zero weight) may turn it into NaN.
    inp = scoring_inputs(gen, B=1, Nh=2, Nkv=2, H=8, d=64, F=2, Ns=33, obs=5, dtype=dtype)
    q, k = inp["q_act"].clone(), inp["k_fut"].clone()
    q[:, 0, :, 0] = q[:, 0, :, 0].abs() + 0.25
    k[0, 0, 7, 0] = float("-inf")
    expected = ref.action_future_scores(q, k, inp["lse"], inp["alpha"])
    assert torch.isfinite(expected).all()
    dev = to(dict(inp, q_act=q, k_fut=k), device)
    poison_allocator(4 * 1 * 2 * 33, device)
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"]).cpu()
    torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-7)


def test_hidden_keys_contribute_zero_even_where_their_term_overflows(device, gen):
    inp = scoring_inputs(gen, B=1, Nh=2, Nkv=1, H=4, d=8, F=2, Ns=7, with_visible=True)
    k = inp["k_fut"].clone()
    k[0, 0, 3] = 1e30  # one future key whose terms are inf (or NaN) for every query
    visible = inp["visible"].clone()
    visible[:, 3] = False  # ... and hidden from every action query
    expected = ref.action_future_scores(inp["q_act"], k, inp["lse"], inp["alpha"], visible=visible)
    assert torch.isfinite(expected).all()
    got = swr.action_future_scores(inp["q_act"].to(device), k.to(device), inp["lse"].to(device),
                                   inp["alpha"].to(device), visible=visible.to(device)).cpu()
    torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-7)


def test_scores_propagate_nan_and_keep_overflow_and_underflow(device, gen):
    inp = scoring_inputs(gen, B=3, Nh=2, Nkv=2, H=4, d=16, F=2, Ns=21)
    q, lse = inp["q_act"].clone(), inp["lse"].clone()
    q[0, 1, 0, 3] = float("nan")  # a query of frame 0 in sample 0: its frame's scores are NaN
    lse[1] -= 200.0  # exp(logit - lse) past float32's range: +inf
    lse[2] += 300.0  # below float32's range: exactly 0
    expected = ref.action_future_scores(q, inp["k_fut"], lse, inp["alpha"])
    dev = to(dict(inp, q_act=q, lse=lse), device)
    poison_allocator(4 * 3 * 2 * 21, device)  # the underflow's zeros must be written, not found
    got = swr.action_future_scores(dev["q_act"], dev["k_fut"], dev["lse"], dev["alpha"]).cpu()
    assert got[0, 0].isnan().all() and got[0, 1].isfinite().all()
    assert (got[1] == float("inf")).all() and (got[2] == 0).all()
    torch.testing.assert_close(got, expected, rtol=2e-5, atol=1e-7, equal_nan=True)


# --------------------------------------------------------------------------
# layer_quality
# --------------------------------------------------------------------------

@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("corrupt", [False, True])
def test_layer_quality_matches_reference(device, gen, dtype, corrupt):
    scores = (torch.rand(3, 7, 4, 97, generator=gen) ** 4).to(dtype)
    scores[0, 2, 1] = 0  # a frame without mass
    if corrupt:  # NaN, inf and negative entries count as 0 (ALGORITHM.md via the reference)
        scores[1, 3, :, :5] = float("nan")
        scores[2, 0, 2, 7] = float("inf")
        scores[2, 6, 0, 11] = float("-inf")
        scores[0, 5, 3, 40:44] = -2.5
        scores[1, 1, 1] = float("nan")  # a whole frame of NaN
    on_device = scores.to(device)
    poison_for_outputs(device, *[4 * 3 * 7] * 3)  # R, E and Q
    got_all = swr.layer_quality(on_device)
    if corrupt:
        assert all(torch.isfinite(t).all() for t in got_all)
    for got, exp in zip(got_all, ref.layer_quality(scores)):
        assert got.dtype == torch.float32 and got.shape == (3, 7)
        torch.testing.assert_close(got.cpu(), exp, rtol=1e-6, atol=1e-7)


def test_layer_quality_known_values(device):
    F, Ns = 2, 8
    uniform = torch.full((1, 1, F, Ns), 0.5 / Ns)  # half the mass, flat: E = 1, Q = 0
    peaked = torch.zeros(1, 1, F, Ns)
    peaked[..., 3] = 0.25  # a quarter of the mass on one token: E = 0, Q = R
    R, E, Q = swr.layer_quality(torch.cat([uniform, peaked], 1).to(device))
    torch.testing.assert_close(R.cpu(), torch.tensor([[0.5, 0.25]]))
    torch.testing.assert_close(E.cpu(), torch.tensor([[1.0, 0.0]]), atol=1e-6, rtol=0)
    torch.testing.assert_close(Q.cpu(), torch.tensor([[0.0, 0.25]]), atol=1e-6, rtol=0)


# --------------------------------------------------------------------------
# select_tokens
# --------------------------------------------------------------------------

def check_selection_invariants(sel, scores_shape, core, anchors):
    B, L, F, Ns = scores_shape
    assert sel.dtype == torch.int64 and sel.shape == (B, F, core + anchors)
    assert ((sel >= 0) & (sel < Ns)).all()
    assert (sel[..., 1:] > sel[..., :-1]).all(), "rows must be strictly ascending"
    for b in range(B):
        sets = [set(sel[b, f].tolist()) for f in range(F)]
        shared = set.intersection(*sets)
        assert len(shared) >= anchors  # the anchors are common to every frame
    return True


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("shape,core,anchors,k_layer", [
    ((2, 7, 4, 97), 20, 15, 3),
    ((1, 3, 1, 10), 4, 3, 6),      # a single frame, K_layer > L
    ((3, 5, 8, 61), 0, 9, 2),      # anchors only
    ((2, 4, 3, 40), 12, 0, 1),     # core only
    ((1, 2, 2, 7), 3, 4, 2),       # core + anchors == Ns
])
def test_select_matches_reference(device, gen, dtype, shape, core, anchors, k_layer):
    scores = (torch.rand(*shape, generator=gen) ** 3).to(dtype)
    expected = ref.select_tokens(scores, core=core, anchors=anchors, informative_layers=k_layer)
    got = swr.select_tokens(scores.to(device), core=core, anchors=anchors,
                            informative_layers=k_layer)
    check_selection_invariants(got.cpu(), shape, core, anchors)
    assert torch.equal(got.cpu(), expected)


def test_select_core_and_anchor_sets_explicitly(gen):
    """Recompute sections 2-3 independently (numpy-free, per formula) and
    compare sets: core from the pool, anchors shared and disjoint from cores."""
    B, L, F, Ns, core, anchors, k_layer, lam = 1, 5, 3, 30, 6, 5, 2, 0.7
    s = torch.rand(B, L, F, Ns, generator=gen, dtype=torch.float64) ** 2
    sel = swr.select_tokens(s.float(), core=core, anchors=anchors, informative_layers=k_layer,
                            cv_penalty=lam)[0]
    s = s.float().double()[0]
    R = s.sum((1, 2)) / F
    p = s / s.sum(-1, keepdim=True)
    E = -(p * p.log()).sum((1, 2)) / (F * math.log(Ns))
    Q = R * (1 - E)
    top_layers = sorted(range(L), key=lambda l: (-Q[l].item(), l))[:k_layer]
    V = sum(Q[l] * s[l] for l in top_layers) / sum(Q[l] for l in top_layers)
    V_all = sum(Q[l] * s[l] for l in range(L)) / Q.sum()
    best = V.max(0).values
    pool = sorted(range(Ns), key=lambda j: (-best[j].item(), j))[:Ns - anchors]
    cores = [set(sorted(pool, key=lambda j: (-V[f, j].item(), j))[:core]) for f in range(F)]
    free = [j for j in range(Ns) if not any(j in c for c in cores)]
    mu, sd = V_all.mean(0), V_all.std(0, unbiased=False)
    key = mu / (1 + lam * sd / mu)
    shared = set(sorted(free, key=lambda j: (-key[j].item(), j))[:anchors])
    for f in range(F):
        assert set(sel[f].tolist()) == cores[f] | shared
        assert not cores[f] & shared


def test_select_all_zero_scores_go_to_smallest_indices(device):
    scores = torch.zeros(2, 4, 3, 20)
    sel = swr.select_tokens(scores.to(device), core=5, anchors=4).cpu()
    assert torch.equal(sel, torch.arange(9).expand(2, 3, 9))


def test_select_ties_break_to_smaller_index(device, gen):
    # Columns drawn from 3 distinct patterns: most positions tie exactly.
    B, L, F, Ns = 2, 4, 3, 41
    patterns = torch.rand(B, L, F, 3, generator=gen)
    which = torch.randint(0, 3, (Ns,), generator=gen)
    scores = patterns[..., which]
    expected = ref.select_tokens(scores, core=7, anchors=6, informative_layers=2)
    got = swr.select_tokens(scores.to(device), core=7, anchors=6, informative_layers=2).cpu()
    assert torch.equal(got, expected)
    check_selection_invariants(got, scores.shape, 7, 6)
    # Single-layer, single-frame, fully tied except one standout: the standout
    # plus the smallest indices.
    one = torch.full((1, 1, 1, 10), 0.1)
    one[..., 7] = 0.5
    sel = swr.select_tokens(one.to(device), core=3, anchors=0).cpu()
    assert sel.tolist() == [[[0, 1, 7]]]


@pytest.mark.parametrize("Ns", [57, 97, 340])
def test_select_identical_columns_tie_to_smallest_indices(device, gen, Ns):
    # Every position has the same scores in every layer and frame: all keys tie
    # exactly, whatever the summation's vector width, so the selection is the
    # first core + anchors indices (the reference once broke this for tails).
    column = torch.rand(2, 6, 4, 1, generator=gen)
    scores = column.expand(2, 6, 4, Ns).contiguous()
    want = torch.arange(11).expand(2, 4, 11)
    assert torch.equal(ref.select_tokens(scores, core=5, anchors=6), want)
    assert torch.equal(swr.select_tokens(scores.to(device), core=5, anchors=6).cpu(), want)


def test_select_nan_inf_negative_count_as_zero(device, gen):
    scores = torch.rand(2, 5, 4, 33, generator=gen)
    bad = scores.clone()
    bad[0, 1, 2, 3] = float("nan")
    bad[0, 2, 0, 5] = float("inf")
    bad[1, 0, 1, 7] = float("-inf")
    bad[1, 3, 3, 9] = -4.0
    clean = torch.where(torch.isfinite(bad) & (bad > 0), bad, torch.zeros_like(bad))
    got = swr.select_tokens(bad.to(device), core=6, anchors=5).cpu()
    check_selection_invariants(got, bad.shape, 6, 5)
    assert torch.equal(got, swr.select_tokens(clean, core=6, anchors=5))
    assert torch.equal(got, ref.select_tokens(bad, core=6, anchors=5))
    all_nan = torch.full((1, 3, 2, 12), float("nan"))
    sel = swr.select_tokens(all_nan.to(device), core=2, anchors=3).cpu()
    assert torch.equal(sel, torch.arange(5).expand(1, 2, 5))


def test_select_is_per_sample(device, gen):
    a = torch.rand(1, 3, 2, 40, generator=gen)
    b = torch.rand(1, 3, 2, 40, generator=gen)
    both = swr.select_tokens(torch.cat([a, b]).to(device), core=8, anchors=4).cpu()
    assert torch.equal(both[0:1], swr.select_tokens(a, core=8, anchors=4))
    assert torch.equal(both[1:2], swr.select_tokens(b, core=8, anchors=4))
    assert not torch.equal(both[0], both[1])


# --------------------------------------------------------------------------
# pack_tokens / scatter_merge
# --------------------------------------------------------------------------

def distinct_rows(gen, B, N, M):
    return torch.stack([torch.randperm(N, generator=gen)[:M] for _ in range(B)])


@pytest.mark.parametrize("dtype", FLOAT_DTYPES)
@pytest.mark.parametrize("index_dtype", [torch.int64, torch.int32])
@pytest.mark.parametrize("D", [1, 33, 128])
def test_pack_and_merge_match_reference(device, gen, dtype, index_dtype, D):
    B, N, M = 3, 57, 23
    x = torch.randn(B, N, D, generator=gen).to(dtype)
    index = distinct_rows(gen, B, N, M).to(index_dtype)
    packed = swr.pack_tokens(x.to(device), index.to(device))
    assert packed.dtype == dtype and packed.shape == (B, M, D)
    assert torch.equal(packed.cpu(), ref.pack_tokens(x, index.long()))

    fresh = torch.randn(B, M, D, generator=gen).to(dtype)
    cached = x.to(device)
    before = cached.clone()
    merged = swr.scatter_merge(fresh.to(device), cached, index.to(device))
    assert torch.equal(cached, before), "scatter_merge must not modify cached"
    want = ref.scatter_merge(fresh, x, index.long())
    assert torch.equal(merged.cpu(), want)
    # In place: the same rows, written into cached itself.
    assert swr.scatter_merge_(fresh.to(device), cached, index.to(device)) is cached
    assert torch.equal(cached.cpu(), want)


def test_merge_in_place_into_strided_cache_touches_only_its_rows(device, gen):
    # A cache whose rows are not contiguous (D strided): written through, and
    # nothing of the surrounding storage changes.
    B, N, M, D = 2, 31, 12, 5
    storage = torch.randn(B, D + 2, N, generator=gen).to(device)
    cached = storage[:, 1:D + 1].transpose(1, 2)
    assert cached.stride(2) != 1
    index = distinct_rows(gen, B, N, M).to(device)
    fresh = torch.randn(B, M, D, generator=gen).to(device)
    want = ref.scatter_merge(fresh, cached, index)
    outside = storage.clone()
    swr.scatter_merge_(fresh, cached, index)
    assert torch.equal(cached, want)
    assert torch.equal(storage[:, 0], outside[:, 0]) and torch.equal(storage[:, D + 1], outside[:, D + 1])


def test_merge_in_place_reads_an_overlapping_packed_before_writing(device, gen):
    # packed a view of the cache's own rows (contiguous, so no copy would be
    # made for layout's sake), and rows written are rows of packed too: every
    # row must be read before any is written.
    for index in (torch.arange(3, 10), torch.arange(6, -1, -1)):
        cached = torch.randn(1, 20, 6, generator=gen).to(device)
        index = index[None].to(device)
        want = ref.scatter_merge(cached[:, :7].clone(), cached, index)
        swr.scatter_merge_(cached[:, :7], cached, index)
        assert torch.equal(cached, want)


def test_pack_repeated_rows_and_strided_x(device, gen):
    x = torch.randn(2, 40, 16, generator=gen).transpose(0, 1).contiguous().transpose(0, 1)
    assert not x.is_contiguous()
    index = torch.randint(0, 40, (2, 70), generator=gen)  # gather may repeat rows
    got = swr.pack_tokens(x.to(device), index.to(device))
    assert torch.equal(got.cpu(), ref.pack_tokens(x, index))


def test_pack_then_merge_round_trip_restores_cached(device, gen):
    x = torch.randn(2, 30, 8, generator=gen).to(device)
    index = distinct_rows(gen, 2, 30, 11).to(device)
    assert torch.equal(swr.scatter_merge(swr.pack_tokens(x, index), x, index), x)
    # Into other rows: a merge that wrote nothing (or copied cached) would pass the above.
    other = torch.randn(2, 30, 8, generator=gen).to(device)
    want = ref.scatter_merge(ref.pack_tokens(x.cpu(), index.cpu()), other.cpu(), index.cpu())
    assert not torch.equal(want, other.cpu())
    assert torch.equal(swr.scatter_merge(swr.pack_tokens(x, index), other, index).cpu(), want)
    target = other.clone()
    assert torch.equal(swr.scatter_merge_(swr.pack_tokens(x, index), target, index).cpu(), want)


def test_empty_index(device, gen):
    x = torch.randn(2, 5, 4, generator=gen).to(device)
    empty = torch.empty(2, 0, dtype=torch.int64, device=device)
    assert swr.pack_tokens(x, empty).shape == (2, 0, 4)
    assert torch.equal(swr.scatter_merge(x[:, :0], x, empty), x)
    target = x.clone()
    assert torch.equal(swr.scatter_merge_(x[:, :0], target, empty), x)


# --------------------------------------------------------------------------
# bad input: clear errors naming the argument, expected and actual
# --------------------------------------------------------------------------

def _scores_args(**over):
    g = torch.Generator().manual_seed(0)
    a = dict(q_act=torch.randn(2, 4, 8, 16, generator=g), k_fut=torch.randn(2, 2, 4 * 5, 16, generator=g),
             lse=torch.randn(2, 4, 8, generator=g), alpha=swr.query_weights(2).expand(4, 2).contiguous())
    a.update(over)
    return a


@pytest.mark.parametrize("over,exc,match", [
    (dict(q_act=torch.randn(2, 4, 8)), ValueError, r"q_act must have 4 dims, got shape \(2, 4, 8\)"),
    (dict(q_act=torch.randn(2, 4, 8, 16).double()), TypeError, "q_act must have dtype in .*got float64"),
    (dict(k_fut=torch.randn(3, 2, 20, 16)), ValueError, r"k_fut must have shape \(B=2, Nkv, F\*Ns, d=16\), got \(3, 2, 20, 16\)"),
    (dict(k_fut=torch.randn(2, 3, 20, 16)), ValueError, "Nh=4 .* multiple of kv heads Nkv=3"),
    (dict(k_fut=torch.randn(2, 2, 21, 16)), ValueError, r"F\*Ns\) = 21 must be a positive multiple of F=4"),
    (dict(lse=torch.randn(2, 3, 8)), ValueError, r"lse must have shape \(B, Nh, H\) = \(2, 4, 8\), got \(2, 3, 8\)"),
    (dict(lse=torch.randn(2, 4, 8).bfloat16()), TypeError, r"lse must have dtype in \(float32\), got bfloat16"),
    (dict(alpha=torch.ones(3, 2)), ValueError, "H=8 .* divisible by .* F=3"),
    (dict(alpha=torch.ones(2, 2)), ValueError, r"alpha must have shape \(F, H/F\) = \(2, 4\), got \(2, 2\)"),
    (dict(visible=torch.ones(8, 20)), TypeError, "visible must have dtype in .*bool.*got float32"),
    (dict(visible=torch.ones(8, 19, dtype=torch.bool)), ValueError, r"visible must have shape \(H, F\*Ns\) = \(8, 20\)"),
    (dict(k_fut=torch.randn(2, 2, 20, 16).half()), TypeError, "k_fut dtype float16 must match q_act dtype float32"),
    (dict(lse=torch.randn(2, 4, 8, device="meta")), RuntimeError, "lse is on meta but q_act is on cpu"),
])
def test_scores_bad_input(over, exc, match):
    a = _scores_args(**over)
    with pytest.raises(exc, match=match):
        swr.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"], visible=a.get("visible"))


def test_scores_bad_scale_and_empty_queries():
    a = _scores_args()
    with pytest.raises(TypeError, match="scale must be a float or None, got str"):
        swr.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"], scale="0.3")
    with pytest.raises(TypeError, match="scale must be a float or None, got bool"):
        swr.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"], scale=True)
    for bad in (float("nan"), float("inf"), -1.0, 0):
        with pytest.raises(ValueError, match=rf"scale must be finite and > 0 \(a softmax scale, d \*\* -0.5 by "
                                             rf"default\), got {bad}"):
            swr.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"], scale=bad)
    with pytest.raises(TypeError, match=r"alpha must have dtype in \(float32, float16, bfloat16\), got float64"):
        swr.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"].double())
    empty = _scores_args(q_act=torch.randn(2, 4, 8, 0), k_fut=torch.randn(2, 2, 20, 0))
    with pytest.raises(ValueError, match=r"q_act must have no empty dimension, got shape \(2, 4, 8, 0\)"):
        swr.action_future_scores(empty["q_act"], empty["k_fut"], empty["lse"], empty["alpha"])


def test_the_reference_refuses_bad_shapes_and_budgets_too():
    # The error messages point users at the reference: it must not reshape a
    # wrong input silently (a transposed lse has the right number of elements).
    a = _scores_args()
    with pytest.raises(ValueError, match=r"lse must have shape \(B, Nh, H\) = \(2, 4, 8\), got \(2, 8, 4\)"):
        ref.action_future_scores(a["q_act"], a["k_fut"], a["lse"].transpose(1, 2), a["alpha"])
    with pytest.raises(ValueError, match=r"alpha must have shape \(F, H/F\)"):
        ref.action_future_scores(a["q_act"], a["k_fut"], a["lse"], torch.ones(3, 2))
    with pytest.raises(ValueError, match=r"visible must have shape \(H, F\*Ns\) = \(8, 20\), got \(8, 19\)"):
        ref.action_future_scores(a["q_act"], a["k_fut"], a["lse"], a["alpha"], visible=torch.ones(8, 19, dtype=torch.bool))
    scores = torch.rand(1, 2, 3, 10)
    for kwargs in (dict(core=5, anchors=6), dict(core=1, anchors=2, informative_layers=0), dict(core=-1, anchors=2)):
        with pytest.raises(ValueError, match="core >= 0, anchors >= 0, informative_layers >= 1|"
                                             "informative_layers must be >= 1, got 0"):
            ref.select_tokens(scores, **kwargs)
    with pytest.raises(ValueError, match=r"scores must have shape \(B, L, F, Ns\), got \(2, 3, 10\)"):
        ref.select_tokens(scores[0], core=1, anchors=1)


@pytest.mark.parametrize("kwargs,exc,match", [
    (dict(core=5, anchors=6), ValueError, r"core \+ anchors = 5 \+ 6 = 11 exceeds tokens per frame Ns=10"),
    (dict(core=-1, anchors=2), ValueError, "core must be >= 0, got -1"),
    (dict(core=1, anchors=-2), ValueError, "anchors must be >= 0, got -2"),
    (dict(core=1.5, anchors=2), TypeError, "core must be an int, got float"),
    (dict(core=1, anchors=2, informative_layers=0), ValueError, "informative_layers must be >= 1"),
    (dict(core=1, anchors=2, cv_penalty=-1.0), ValueError, "cv_penalty must be finite and >= 0"),
    (dict(core=1, anchors=2, cv_penalty=float("nan")), ValueError, "cv_penalty must be finite and >= 0, got nan"),
])
def test_select_bad_input(kwargs, exc, match):
    with pytest.raises(exc, match=match):
        swr.select_tokens(torch.rand(1, 2, 3, 10), **kwargs)


def test_select_and_quality_bad_scores():
    with pytest.raises(ValueError, match=r"scores must have 4 dims, got shape \(2, 3, 10\)"):
        swr.select_tokens(torch.rand(2, 3, 10), core=1, anchors=1)
    with pytest.raises(TypeError, match="scores must have dtype"):
        swr.layer_quality(torch.rand(1, 2, 3, 10).double())
    with pytest.raises(ValueError, match="empty dimension"):
        swr.layer_quality(torch.rand(1, 0, 3, 10))


@pytest.mark.parametrize("call,exc,match", [
    (lambda: swr.pack_tokens(torch.randn(2, 5, 3), torch.tensor([[0, 5]] * 2)), IndexError,
     r"index values must lie in \[0, 5\), got min 0 and max 5"),
    (lambda: swr.pack_tokens(torch.randn(2, 5, 3), torch.tensor([[0, -1]] * 2)), IndexError, "got min -1"),
    (lambda: swr.pack_tokens(torch.randn(2, 5, 3), torch.zeros(2, 2)), TypeError,
     "index must have dtype int64 or int32, got float32"),
    (lambda: swr.pack_tokens(torch.randn(2, 5, 3), torch.zeros(3, 2, dtype=torch.long)), ValueError,
     "index batch 3 must match x batch 2"),
    (lambda: swr.pack_tokens(torch.randn(5, 3), torch.zeros(5, 2, dtype=torch.long)), ValueError,
     "x must have 3 dims"),
    (lambda: swr.pack_tokens(torch.randn(2, 5, 3), torch.zeros(2, 2, dtype=torch.long, device="meta")),
     RuntimeError, "index is on meta but x is on cpu"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 4), torch.zeros(2, 2, dtype=torch.long)),
     ValueError, r"packed must have shape \(B=2, M, D=4\), got \(2, 2, 3\)"),
    (lambda: swr.scatter_merge(torch.randn(1, 2, 3), torch.randn(1, 5, 3, device="meta"), torch.tensor([[0, 1]])),
     RuntimeError, "cached is on meta but packed is on cpu"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 3), [[0, 1], [2, 3]]),
     TypeError, "index must be a torch.Tensor, got list"),
    (lambda: swr.scatter_merge_(torch.randn(2, 2, 3), torch.randn(2, 5, 3), [[0, 1], [2, 3]]),
     TypeError, "index must be a torch.Tensor, got list"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3).half(), torch.randn(2, 5, 3), torch.zeros(2, 2, dtype=torch.long)),
     TypeError, "packed dtype float16 must match cached dtype float32"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.zeros(2, 3, dtype=torch.long)),
     ValueError, r"index must have shape \(B, M\) = \(2, 2\), got \(2, 3\)"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[0, 9]] * 2)),
     IndexError, r"\[0, 5\)"),
    (lambda: swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[1, 1], [0, 2]])),
     ValueError, "distinct"),
    (lambda: swr.scatter_merge_(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[1, 1], [0, 2]])),
     ValueError, "distinct"),
    (lambda: swr.scatter_merge_(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[0, 5]] * 2)),
     IndexError, r"\[0, 5\)"),
    (lambda: swr.scatter_merge_(torch.randn(2, 2, 4), torch.randn(2, 5, 3), torch.zeros(2, 2, dtype=torch.long)),
     ValueError, r"packed must have shape \(B=2, M, D=3\), got \(2, 2, 4\)"),
    (lambda: swr.scatter_merge_(torch.randn(2, 2, 3), torch.randn(1, 5, 3).expand(2, 5, 3), torch.tensor([[0, 1]] * 2)),
     RuntimeError, "more than one element of the written-to tensor"),
])
def test_packing_bad_input(call, exc, match):
    with pytest.raises(exc, match=match):
        call()


def test_in_place_merge_writes_only_the_kept_rows_of_a_strided_cache():
    # Rows that overlap in memory (stride 2 < D = 3): only the kept row may be
    # written, as the reference's scatter_ does, never a stale copy of the rest.
    def overlapping():
        return torch.arange(12.0).as_strided((1, 4, 3), (12, 2, 1))
    index, packed = torch.tensor([[1]]), torch.full((1, 1, 3), -1.0)
    want = ref.scatter_merge_(packed, overlapping(), index)
    got = swr.scatter_merge_(packed, overlapping(), index)
    assert torch.equal(got, want) and torch.equal(got.as_strided((12,), (1,)), want.as_strided((12,), (1,)))


def test_in_place_merge_refuses_autograd_and_bumps_the_version():
    cached, packed, index = torch.randn(1, 4, 3), torch.randn(1, 2, 3), torch.tensor([[0, 2]])
    leaf = torch.randn(1, 4, 3, requires_grad=True)
    with pytest.raises(RuntimeError, match="scatter_merge_: cached requires grad"):
        swr.scatter_merge_(packed, leaf, index)
    with torch.no_grad():
        swr.scatter_merge_(packed, leaf, index)  # fine without autograd
    # A tensor saved for a backward pass and then merged into: autograd must notice.
    weight = torch.randn(1, 4, 3, requires_grad=True)
    loss = (weight * cached).sum()  # saves cached for the gradient of weight
    version = cached._version
    swr.scatter_merge_(packed, cached, index)
    assert cached._version > version
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        loss.backward()


def test_compiled_ops_check_their_arguments_too():
    # A direct torch.ops call bypasses ops.py; the C++ checks must still refuse.
    with pytest.raises(RuntimeError, match=r"outside \[0, 5\)"):
        torch.ops.sparse_wam_rt.pack_tokens(torch.randn(2, 5, 3), torch.tensor([[0, 7]] * 2))
    with pytest.raises(RuntimeError, match="row 1 repeats 2"):  # rows are copied in parallel: no repeats
        torch.ops.sparse_wam_rt.scatter_merge_(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[0, 1], [2, 2]]))
    with pytest.raises(RuntimeError, match="row 0 repeats 3"):  # the functional merge on the CPU too
        swr.scatter_merge(torch.randn(2, 2, 3), torch.randn(2, 5, 3), torch.tensor([[3, 3], [0, 1]]), check_index=False)
    with pytest.raises(RuntimeError, match="core \\+ anchors = 5 \\+ 6 exceeds Ns = 10"):
        torch.ops.sparse_wam_rt.select_tokens(torch.rand(1, 2, 3, 10), 5, 6, 6, 1.0)
    with pytest.raises(RuntimeError, match="exceeds Ns = 10"):  # a sum past int64's range is refused too
        torch.ops.sparse_wam_rt.select_tokens(torch.rand(1, 2, 3, 10), 2**62, 2**62, 6, 1.0)
    with pytest.raises(RuntimeError, match="H=8 must be divisible by F=3"):
        torch.ops.sparse_wam_rt.action_future_scores(torch.randn(1, 2, 8, 4), torch.randn(1, 2, 9, 4),
                                                     torch.randn(1, 2, 8), torch.ones(3, 2), 0.5, None)
    with pytest.raises(RuntimeError, match="scale must be finite and > 0, got nan"):
        torch.ops.sparse_wam_rt.action_future_scores(torch.randn(1, 2, 8, 4), torch.randn(1, 2, 8, 4),
                                                     torch.randn(1, 2, 8), torch.ones(2, 4), float("nan"), None)
    with pytest.raises(RuntimeError, match="lse must be float32, got Half"):
        torch.ops.sparse_wam_rt.action_future_scores(torch.randn(1, 2, 8, 4), torch.randn(1, 2, 8, 4),
                                                     torch.randn(1, 2, 8).half(), torch.ones(2, 4) / 4, 0.5, None)


def test_missing_backend_is_a_clear_error(monkeypatch):
    # As on a build without this device's kernels (a CPU-only build given CUDA tensors).
    monkeypatch.setitem(swr.ops._KERNEL_DEVICES, "pack_tokens", frozenset())
    with pytest.raises(RuntimeError, match="pack_tokens: no kernel for device cpu in this build"):
        swr.pack_tokens(torch.randn(2, 5, 3), torch.zeros(2, 2, dtype=torch.long))


def test_meta_and_fake_tensors_take_the_fake_kernels():
    """Shape inference without data: meta tensors (with the default index
    check, which has no values to read) and FakeTensorMode give the shapes and
    dtypes of the real call."""
    from torch._subclasses.fake_tensor import FakeTensorMode

    def calls(dev):
        q = torch.randn(2, 4, 8, 16, device=dev)
        k = torch.randn(2, 2, 4 * 9, 16, device=dev)
        lse, alpha = torch.randn(2, 4, 8, device=dev), torch.full((4, 2), 0.5, device=dev)
        scores = torch.rand(2, 3, 4, 9, device=dev)
        x, index = torch.randn(2, 9, 5, device=dev), torch.tensor([[0, 2, 5, 8], [1, 3, 4, 7]], device=dev)
        packed = torch.randn(2, 4, 5, device=dev)
        return [swr.action_future_scores(q, k, lse, alpha), *swr.layer_quality(scores),
                swr.select_tokens(scores, core=2, anchors=3), swr.pack_tokens(x, index),
                swr.scatter_merge(packed, x, index)]

    want = [(tuple(t.shape), t.dtype) for t in calls("cpu")]
    meta = calls("meta")
    assert all(t.is_meta for t in meta) and [(tuple(t.shape), t.dtype) for t in meta] == want
    with FakeTensorMode():
        fake = calls("cpu")
    assert [(tuple(t.shape), t.dtype) for t in fake] == want


def test_ops_refuse_inputs_that_autograd_tracks():
    """No op has a backward: an input that requires grad is refused while grad
    mode is on (its gradient would otherwise silently never arrive), and taken
    under no_grad."""
    tracked = lambda *shape: torch.randn(*shape, requires_grad=True)  # noqa: E731
    index = torch.tensor([[0, 2]])
    cases = {
        "action_future_scores: q_act, lse requires grad": lambda: swr.action_future_scores(
            tracked(1, 2, 4, 8), torch.randn(1, 2, 2 * 3, 8), tracked(1, 2, 4), torch.full((2, 2), 0.5)),
        "layer_quality: scores requires grad": lambda: swr.layer_quality(tracked(1, 2, 2, 5)),
        "pack_tokens: x requires grad": lambda: swr.pack_tokens(tracked(1, 4, 3), index),
        "scatter_merge: packed requires grad": lambda: swr.scatter_merge(tracked(1, 2, 3), torch.randn(1, 4, 3), index),
        "scatter_merge_: cached requires grad": lambda: swr.scatter_merge_(torch.randn(1, 2, 3), tracked(1, 4, 3), index),
    }
    for message, call in cases.items():
        with pytest.raises(RuntimeError, match=message + ", and the op has no backward"):
            call()
        with torch.no_grad():
            call()


# --------------------------------------------------------------------------
# registration: opcheck and torch.compile
# --------------------------------------------------------------------------

def _op_samples(device, gen):
    inp = to(scoring_inputs(gen, B=2, Nh=4, Nkv=2, H=8, d=16, F=4, Ns=9, with_visible=True), device)
    scores = torch.rand(2, 3, 4, 9, generator=gen).to(device)
    x = torch.randn(2, 9, 5, generator=gen).to(device)
    index = distinct_rows(gen, 2, 9, 4).to(device)
    return [
        (torch.ops.sparse_wam_rt.action_future_scores,
         (inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"], 0.25, inp["visible"])),
        (torch.ops.sparse_wam_rt.action_future_scores,
         (inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"], 0.25, None)),
        (torch.ops.sparse_wam_rt.layer_quality, (scores,)),
        (torch.ops.sparse_wam_rt.select_tokens, (scores, 3, 2, 2, 1.0)),
        (torch.ops.sparse_wam_rt.pack_tokens, (x, index)),
        (torch.ops.sparse_wam_rt.scatter_merge, (torch.randn(2, 4, 5, generator=gen).to(device), x, index)),
        (torch.ops.sparse_wam_rt.scatter_merge_, (torch.randn(2, 4, 5, generator=gen).to(device), x.clone(), index)),
    ]


def test_opcheck(device, gen):
    for op, args in _op_samples(device, gen):
        torch.library.opcheck(op, args)


def test_torch_compile_fullgraph_traces_through_all_ops(device, gen):
    inp = to(scoring_inputs(gen, B=2, Nh=4, Nkv=2, H=8, d=16, F=4, Ns=9), device)
    x = torch.randn(2, 4 * 9, 6, generator=gen).to(device)

    def pilot_bookkeeping(q, k, lse, alpha, x):
        per_layer = [swr.action_future_scores(q * (1 + l), k, lse, alpha, scale=0.25) for l in range(3)]
        scores = torch.stack(per_layer, dim=1)
        _, _, quality = swr.layer_quality(scores)
        sel = swr.select_tokens(scores, core=3, anchors=2, informative_layers=2)
        offsets = torch.arange(4, device=sel.device).view(1, 4, 1) * 9
        index = (sel + offsets).flatten(1)
        packed = swr.pack_tokens(x, index, check_index=False)
        merged = swr.scatter_merge(packed * 2, x, index, check_index=False)
        in_place = swr.scatter_merge_(packed * 3, x.clone(), index, check_index=False)
        return quality, index, merged, in_place

    args = (inp["q_act"], inp["k_fut"], inp["lse"], inp["alpha"], x)
    eager = pilot_bookkeeping(*args)
    torch._dynamo.reset()
    compiled = torch.compile(pilot_bookkeeping, fullgraph=True, backend="aot_eager")(*args)
    for e, c in zip(eager, compiled):
        assert torch.equal(e, c)
    # The in-place merge into a graph input (what a sparse step does to its cache).
    def merge_into(cache, packed, index):
        return swr.scatter_merge_(packed * 2, cache, index, check_index=False)

    index, packed = eager[1], swr.pack_tokens(x, eager[1])
    want, cache = merge_into(x.clone(), packed, index), x.clone()
    torch._dynamo.reset()
    got = torch.compile(merge_into, fullgraph=True, backend="aot_eager")(cache, packed, index)
    assert torch.equal(cache, want) and torch.equal(got, want)
