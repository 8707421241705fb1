"""The Pilot engine: keep-all equivalence, packing, schedule, cache, profiling, validation."""

import math
import weakref

import numpy as np
import pytest
import torch

import sparse_wam_rt.ops as ops
from sparse_wam_rt import reference
from sparse_wam_rt.adapters import JointWAMAdapter, Segment, TokenLayout, WAMAdapter
from sparse_wam_rt.models import WAMConfig, WAMInputs, build_model, get_preset
from sparse_wam_rt.pilot import SamplerConfig, SparseConfig, enable, flow_matching_sigmas
from sparse_wam_rt.pilot.attention import LayoutAttention, plan_query_blocks
from sparse_wam_rt.pilot.engine import DenseStep, ProfiledStep
from sparse_wam_rt.pilot.measures import core_score_maps, cross_frame_overlap, cross_step_overlap, overlap
from sparse_wam_rt.pilot.profiling import ScoreProfiler

from pilot_helpers import (PRESET_CASES, inputs_and_noise, keep_all, make_policy, rel_err,
                           take_the_graphs_path_on_the_cpu, tiny_variant)


# -- the strongest test: keep-all reproduces dense ----------------------------------

@pytest.mark.parametrize("full_steps", [(0,), (0, 2)], ids=["default", "refresh"])
@pytest.mark.parametrize("name", PRESET_CASES)
def test_keep_all_reproduces_dense(name, full_steps):
    policy = keep_all(name, full_steps=full_steps)
    assert policy.packed_layout.total == policy.layout.total
    inputs, noise = inputs_and_noise(policy, batch=2)
    dense = policy.sample_dense(inputs, noise=noise)
    sparse = policy.sample(inputs, noise=noise)
    assert sparse.selection.shape == (2, policy.layout.future_frames, policy.layout.tokens_per_frame)
    assert rel_err(sparse.actions, dense.actions) <= 1e-5
    assert rel_err(sparse.future_latents, dense.future_latents) <= 1e-5


def test_sparse_run_is_close_but_not_equal_to_dense():
    # A sanity bound (this seed: actions 0.009, latents 0.09); the oracle below is the real check.
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy)
    dense, sparse = policy.sample_dense(inputs, noise=noise), policy.sample(inputs, noise=noise)
    assert 0 < rel_err(sparse.actions, dense.actions) < 0.05
    assert 0 < rel_err(sparse.future_latents, dense.future_latents) < 0.15


@pytest.mark.parametrize("name", ["tiny", "fastwam-joint", "cosmos3-nano"])
def test_a_partial_sparse_step_is_the_dense_forward_with_the_omitted_keys_hidden(name):
    """An oracle for a sparse step that keeps only some tokens, independent of
    the packing: every layer but attention works token by token (rotary
    positions stay the original ones), so the packed forward's velocities at
    the kept rows equal a dense forward whose attention hides every omitted
    future token as a key."""
    policy = make_policy(name, num_steps=4)
    eng, layout = policy.engine, policy.engine.layout
    inputs, (x_f, x_a) = inputs_and_noise(policy)
    with torch.inference_mode():
        chunk = eng.run_chunk(inputs, (x_f, x_a))
        ctx = eng.adapter.prepare(inputs, unconditional=eng.sampler.branches == 2)
        step = eng.build_sparse_step(ctx, chunk.selection)
        sigma = eng.sigmas("cpu")[1]
        v_f, v_a = step(x_f, x_a, sigma, torch.zeros_like(x_f))
        kept = step.plan.kept_mask()  # (B, F*Ns)
        assert 0 < kept.sum() < kept.numel()  # a partial selection
        keep = torch.ones(kept.shape[0], layout.total, dtype=torch.bool)
        f0, f1 = layout.bounds(layout.future.name)
        keep[:, f0:f1] = kept
        keep = keep.repeat(eng.sampler.branches, 1)  # both guidance branches keep the same tokens
        mask = layout.visibility_mask()[None] & keep[:, None, :]  # (rows, N, N)

        def omitted_keys_hidden(layer, q, k, v, scale=None):
            return torch.nn.functional.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None],
                                                                    scale=scale, enable_gqa=True)
        want_f, want_a = DenseStep(eng.adapter, ctx, omitted_keys_hidden, eng.sampler)(x_f, x_a, sigma)
    torch.testing.assert_close(v_f[kept], want_f[kept], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(v_a, want_a, rtol=1e-4, atol=1e-5)
    assert torch.equal(v_f[~kept], torch.zeros_like(v_f[~kept]))  # omitted rows: the cache's


@pytest.mark.parametrize("text_mode, mot, mask", [("cross", True, "fastwam"), ("prefix", True, "fastwam"),
                                                  ("prefix", False, "fastwam"), ("prefix", True, "full"),
                                                  ("prefix", False, "full")])
def test_cached_clean_keys_and_values_change_no_chunk(text_mode, mot, mask):
    """The engine on a model with cache_clean_kv (tiny: guidance 2, so both
    branches' clean rows are cached; with a text prefix, two key-only
    segments): its sparse and dense chunks equal those of the same weights
    without the cache, selection included, while its layouts mark the clean
    segments key-only."""
    results = {}
    for cache in (False, True):
        cfg = tiny_variant(text_mode, mot, mask, cache_clean_kv=cache)
        policy = enable(build_model(cfg, seed=2), SparseConfig(core=24, anchors=12, informative_layers=2),
                        sampler=SamplerConfig(num_steps=4, shift=cfg.shift, guidance_scale=cfg.guidance_scale))
        inputs, noise = inputs_and_noise(policy)
        results[cache] = policy.sample(inputs, noise=noise), policy.sample_dense(inputs, noise=noise)
    assert policy.layout.key_only_names == policy.packed_layout.key_only_names == cfg.cached_segments
    cached_tokens = sum(n for name, n in cfg.segments() if name in cfg.cached_segments)
    assert cached_tokens and policy.packed_layout.query_total == policy.packed_layout.total - cached_tokens
    (sparse, dense), (sparse_cached, dense_cached) = results[False], results[True]
    assert torch.equal(sparse_cached.selection, sparse.selection)
    for got, want in ((sparse_cached, sparse), (dense_cached, dense)):
        torch.testing.assert_close(got.actions, want.actions, rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(got.future_latents, want.future_latents, rtol=1e-5, atol=1e-6)
    assert rel_err(sparse.actions, dense.actions) > 1e-4  # a partial selection: sparse is not dense


def test_a_dense_chunk_is_the_euler_loop_of_section_4():
    # Independent of euler_update: the loop written out from ALGORITHM.md.
    policy = make_policy("tiny", num_steps=3)
    eng = policy.engine
    inputs, (x_f, x_a) = inputs_and_noise(policy)
    out = policy.sample_dense(inputs, noise=(x_f, x_a))
    s = flow_matching_sigmas(3, eng.sampler.shift)
    with torch.inference_mode():
        step = DenseStep(eng.adapter, eng.adapter.prepare(inputs, unconditional=True), eng.dense_attention,
                         eng.sampler)
        for k in range(3):
            v_f, v_a = step(x_f, x_a, s[k])
            x_f, x_a = x_f + (s[k + 1] - s[k]) * v_f, x_a + (s[k + 1] - s[k]) * v_a
    torch.testing.assert_close(out.actions, x_a, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out.future_latents, x_f, rtol=1e-5, atol=1e-6)


# -- packing ------------------------------------------------------------------------------

class SpyAdapter(WAMAdapter):
    """Delegates to the reference adapter; records what each forward saw."""

    def __init__(self, inner):
        self.inner, self.model, self.config = inner, inner.model, inner.config
        self.seen = []  # (future tokens, attention q length per layer)

    def layout(self):
        return self.inner.layout()

    def attention_spec(self):
        return self.inner.attention_spec()

    def latent_shapes(self):
        return self.inner.latent_shapes()

    def batch_size(self, c):
        return self.inner.batch_size(c)

    def prepare(self, c, *, unconditional):
        return self.inner.prepare(c, unconditional=unconditional)

    def forward(self, ctx, x_f, x_a, sigma, attention):
        lengths = []

        def spy(layer, q, k, v, scale=None):
            lengths.append(q.shape[2])
            return attention(layer, q, k, v, scale=scale)
        out = self.inner.forward(ctx, x_f, x_a, sigma, spy)
        self.seen.append((x_f.shape[1], lengths))
        return out


def test_packed_sequence_has_the_documented_length():
    name = "cosmos3-nano"  # text prefix + obs + 8 frames + 32 actions
    base = make_policy(name, core=4, anchors=3)
    spy = SpyAdapter(base.adapter)
    policy = enable(spy, base.config, sampler=base.sampler)
    policy.sample(*inputs_and_noise(policy)[:1], generator=torch.Generator().manual_seed(0))
    cfg = base.adapter.config
    context = cfg.text_tokens + cfg.tokens_per_frame
    packed = context + cfg.action_horizon + cfg.future_frames * (4 + 3)
    dense = context + cfg.action_horizon + cfg.future_frames * cfg.tokens_per_frame
    assert policy.packed_layout.total == packed
    seen = spy.seen
    assert seen[0] == (cfg.future_frames * cfg.tokens_per_frame, [dense] * cfg.num_layers)
    assert all(s == (cfg.future_frames * 7, [packed] * cfg.num_layers) for s in seen[1:])
    assert len(seen) == base.sampler.num_steps


@pytest.mark.parametrize("batch", [1, 2])
def test_pack_plan_indices_and_context(batch):
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy, batch=batch)
    eng = policy.engine
    with torch.inference_mode():
        chunk = eng.run_chunk(inputs, noise)
        ctx = eng.adapter.prepare(inputs, unconditional=True)
        step = eng.build_sparse_step(ctx, chunk.selection)
    plan, ns = step.plan, eng.layout.tokens_per_frame
    B, F, K = chunk.selection.shape
    assert torch.equal(plan.future_index.view(B, F, K) - torch.arange(F)[:, None] * ns, chunk.selection)
    # guidance branches share the conditional branch's selection
    assert torch.equal(plan.row_future_index[:B], plan.row_future_index[B:])
    # The batch-1 rotary table is packed once where every row keeps the same
    # positions (one sample), else once per forward row.
    rope = plan.pack_context(ctx).tokens["rope"].data
    # The step packs that context itself, from the full context's tensors.
    assert step.context is ctx
    assert any(t is ctx.tokens["rope"].data for t in step.context_tensors())
    assert ctx.tokens["rope"].data.shape[0] == 1
    assert rope.shape == (1 if B == 1 else 2 * B, eng.packed_layout.total, *rope.shape[2:])
    full = ctx.tokens["rope"].data[0]
    obs = eng.layout.bounds("obs")[1]
    for b in range(2 * B):
        row = rope[b if rope.shape[0] > 1 else 0]
        assert torch.equal(row, full[plan.span_index(eng.layout.names)[b]])
        assert torch.equal(row[obs:obs + F * K], full[obs + plan.row_future_index[b]])
    assert plan.kept_mask().sum(1).eq(F * K).all()


@pytest.mark.parametrize("path", ["eager", "graphs-on-cpu"])
def test_a_sparse_chunk_keeps_no_index_maps_beside_its_selection(monkeypatch, path):
    """The sparse step makes the selection's index maps inside its function
    (with CUDA graphs they are then scratch of the graph's pool): the chunk
    hands the step its selection, and the plan it keeps has built no map."""
    policy = make_policy("tiny", backend="eager")
    engine = policy.engine
    if path == "graphs-on-cpu":
        take_the_graphs_path_on_the_cpu(monkeypatch)
    built, build = [], engine.build_sparse_step
    monkeypatch.setattr(engine, "build_sparse_step",
                        lambda ctx, selection: built.append(build(ctx, selection)) or built[-1])
    conditions, noise = inputs_and_noise(policy, batch=1)
    chunk = policy.sample(conditions, noise=noise).chunk
    (step,) = built
    not_floating = [t for t in step.inputs(*[torch.empty(0)] * 4) if not t.is_floating_point()]
    assert len(not_floating) == 1 and not_floating[0] is step.plan.selection
    assert torch.equal(step.plan.selection, chunk.selection)
    plan = step.plan
    assert plan._future_index is None and plan._row_future_index is None and not plan._span_index
    # Asked for, the maps are those of the selection (computed then, once).
    F, ns = engine.layout.future_frames, engine.layout.tokens_per_frame
    assert torch.equal(plan.future_index.view(chunk.selection.shape) - torch.arange(F)[:, None] * ns,
                       chunk.selection)
    assert plan.future_index is plan.future_index


def test_pack_context_refuses_indices_that_do_not_match_the_context():
    from sparse_wam_rt.pilot.packing import pack_context

    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy, batch=1)
    eng = policy.engine
    with torch.inference_mode():
        chunk = eng.run_chunk(inputs, noise)
        ctx = eng.adapter.prepare(inputs, unconditional=True)
        plan = eng.build_sparse_step(ctx, chunk.selection).plan
        indices = plan.context_indices(ctx)
        assert len(indices) == 1  # the rotary table
        with pytest.raises(ValueError, match="no index for context tensor 'rope'"):
            pack_context(ctx, eng.layout.future.name, [])
        with pytest.raises(ValueError, match="2 indices for fewer context tensors"):
            pack_context(ctx, eng.layout.future.name, indices * 2)
        with pytest.raises(ValueError, match="the plan expects B \\* branches = 2"):
            plan.context_indices(eng.adapter.prepare(inputs, unconditional=False))


@pytest.mark.parametrize("full_steps", [(0,), (0, 2)], ids=["default", "refresh"])
def test_omitted_tokens_take_the_cached_velocity_and_actions_are_recomputed(full_steps):
    policy = make_policy("tiny", num_steps=4, full_steps=full_steps)
    inputs, noise = inputs_and_noise(policy)
    out = policy.sample(inputs, noise=noise, trace=True)
    records = out.chunk.records
    assert [r.kind for r in records] == ["full" if k in full_steps else "sparse" for k in range(4)]
    # Each sparse step runs on its latest full step's selection and cache. The
    # result keeps the last selection; step 0's is that of the same chunk
    # without the refresh (the same model and inputs up to step 0).
    selections = {full_steps[-1]: out.selection}
    if len(full_steps) > 1:
        selections[0] = make_policy("tiny", num_steps=4).sample(inputs, noise=noise).selection
    F, Ns = out.selection.shape[1], policy.layout.tokens_per_frame
    latest = None
    for k, r in enumerate(records):
        if r.kind == "full":
            latest = k
            continue
        cache = records[latest].v_future
        assert r.cached is cache  # the trace's cache is its full step's record, not a copy
        kept_rows = (selections[latest] + torch.arange(F)[:, None] * Ns).flatten(1)
        mask = torch.zeros(cache.shape[:2], dtype=torch.bool).scatter_(1, kept_rows, True)
        assert torch.equal(r.v_future[~mask], cache[~mask])                 # omitted: cached, exactly
        assert not torch.equal(r.v_future[mask], cache[mask])               # kept: this step's
        # The trace's packed velocity: the kept rows, in the plan's index order.
        rows = kept_rows[:, :, None].expand(-1, -1, cache.shape[-1])
        assert torch.equal(r.v_future_packed, r.v_future.gather(1, rows))
    if len(full_steps) > 1:  # the refresh step re-profiled: a new cache
        assert not torch.equal(records[2].v_future, records[1].v_future)
    actions = [r.v_action for r in records]
    assert all(not torch.equal(a, b) for a, b in zip(actions, actions[1:]))


def test_sparse_step_merges_into_the_cache_in_place():
    # Its velocity is the cache itself: kept rows this step's, omitted rows the cache's.
    policy = make_policy("tiny", num_steps=4)
    inputs, noise = inputs_and_noise(policy)
    eng = policy.engine
    with torch.inference_mode():
        chunk = eng.run_chunk(inputs, noise)
        step = eng.build_sparse_step(eng.adapter.prepare(inputs, unconditional=True), chunk.selection)
        cached = torch.randn_like(noise[0])
        before = cached.clone()
        v_future, _ = step(noise[0], noise[1], eng.sigmas("cpu")[1], cached)
    assert v_future is cached
    mask = step.plan.kept_mask()
    assert torch.equal(cached[~mask], before[~mask]) and not torch.equal(cached[mask], before[mask])


def emulate_graph_outputs(monkeypatch):
    """Every StepRunner then returns outputs the way a replayed CUDA graph
    does, on the CPU: one set of buffers per runner and step structure,
    rewritten in place at every call (NaN or -1 before the first), and
    ``reuses_outputs`` reports True."""
    from sparse_wam_rt.pilot.engine import StepRunner

    plain_call = StepRunner.__call__
    outputs = {}  # (runner, step type, structure) -> the buffers a graph would own

    def replay_like(self, step, step_inputs):
        out = plain_call(self, step, step_inputs)
        bufs = outputs.setdefault((id(self), type(step), step.structure()), tuple(
            torch.full_like(t, float("nan") if t.is_floating_point() else -1) for t in out))
        for b, t in zip(bufs, out):
            b.copy_(t)
        return bufs

    monkeypatch.setattr(StepRunner, "__call__", replay_like)
    monkeypatch.setattr(StepRunner, "reuses_outputs", property(lambda self: True))


def test_trace_and_scores_outlive_replays_that_reuse_their_outputs(monkeypatch):
    """A replayed CUDA graph returns the same output tensors at every replay,
    overwritten in place. Emulated on the CPU: each runner copies its outputs
    into buffers of its own and returns those; what a chunk keeps (its trace,
    its scores) must match a run whose outputs are fresh tensors, also after
    the next chunk has run."""
    policy = make_policy("tiny", num_steps=4, full_steps=(0, 2))
    inputs, noise = inputs_and_noise(policy)
    fresh = policy.sample(inputs, noise=noise, trace=True).chunk
    with torch.inference_mode():
        fresh_profile = policy.engine.run_chunk(inputs, noise, mode="profile")

    emulate_graph_outputs(monkeypatch)
    first = policy.sample(inputs, noise=noise, trace=True).chunk
    other = (torch.randn_like(noise[0]), torch.randn_like(noise[1]))
    with torch.inference_mode():
        first_profile = policy.engine.run_chunk(inputs, noise, mode="profile")
    policy.sample(inputs, noise=other, trace=True)  # overwrites every buffer again
    with torch.inference_mode():
        policy.engine.run_chunk(inputs, other, mode="profile")
    assert [r.kind for r in first.records] == ["full", "sparse", "full", "sparse"]
    assert torch.equal(first.scores, fresh.scores)
    assert torch.equal(first.selection, fresh.selection)
    assert len(first_profile.step_scores) == len(fresh_profile.step_scores) == 4
    assert all(torch.equal(a, b) for a, b in zip(first_profile.step_scores, fresh_profile.step_scores))
    assert torch.equal(first_profile.scores, fresh_profile.scores)
    for got, want in zip(first.records, fresh.records):
        for name in ("v_future", "v_action", "v_future_packed", "cached"):
            a, b = getattr(got, name), getattr(want, name)
            assert (a is None) == (b is None), name
            assert a is None or torch.equal(a, b), (got.step, name)


@pytest.mark.parametrize("keep_scores", [None, True, False])
def test_keep_scores_decides_whether_a_sparse_chunk_returns_its_scores(monkeypatch, keep_scores):
    """Whether the scores are kept changes nothing else: the full step selects
    inside itself when they are not (as a recorded graph would), and the
    selection, the trace and the actions are those of a run that keeps them.
    Emulated graph outputs (one buffer per step kind, rewritten per call) must
    leave each chunk its own selection."""
    from sparse_wam_rt.pilot.engine import PilotEngine

    want_policy = make_policy("tiny", num_steps=4, full_steps=(0, 2))
    inputs, noise = inputs_and_noise(want_policy)
    other = (torch.randn_like(noise[0]), torch.randn_like(noise[1]))
    want = want_policy.sample(inputs, noise=noise, trace=True)
    assert want.chunk.scores is not None  # eager, default: kept

    emulate_graph_outputs(monkeypatch)
    monkeypatch.setattr(PilotEngine, "backend", property(lambda self: "graphs"))  # as on a GPU
    policy = make_policy("tiny", num_steps=4, full_steps=(0, 2), keep_scores=keep_scores)
    with torch.inference_mode():
        runner = lambda: policy.engine.run_chunk(inputs, noise, trace=True)  # noqa: E731
        got = runner()
        policy.engine.run_chunk(inputs, other)  # rewrites every emulated buffer
    assert policy.engine.keeps_scores() is bool(keep_scores)
    assert torch.equal(got.selection, want.selection)
    assert (got.scores is None) == (not keep_scores)
    if keep_scores:
        assert torch.equal(got.scores, want.chunk.scores)
    for g, w in zip(got.records, want.chunk.records):
        assert torch.equal(g.v_future, w.v_future) and torch.equal(g.v_action, w.v_action)
    assert torch.equal(got.actions, want.actions)


def test_keep_scores_must_be_a_bool_or_none():
    with pytest.raises(TypeError, match="keep_scores must be None, True or False, got 1"):
        SparseConfig(core=2, anchors=1, keep_scores=1)


def test_eager_chunks_keep_one_score_map_and_no_per_layer_maps(monkeypatch):
    """Sparse-WAM's own memory on top of dense's: with outputs that are new
    tensors (eager), the chunk's scores are the full step's own stack, not a
    copy, and no per-layer (B, F, Ns) map outlives the full step (the engine
    reuses one profiler across chunks)."""
    per_layer, stacks = [], []
    real_scores, real_stack = ops.action_future_scores, ScoreProfiler.scores

    def tracked_scores(*a, **k):
        out = real_scores(*a, **k)
        per_layer.append(weakref.ref(out))
        return out

    def tracked_stack(self):
        out = real_stack(self)
        stacks.append(out)
        return out
    monkeypatch.setattr(ops, "action_future_scores", tracked_scores)
    monkeypatch.setattr(ScoreProfiler, "scores", tracked_stack)
    policy = make_policy("tiny", num_steps=3)
    inputs, noise = inputs_and_noise(policy)
    for _ in range(2):  # the second chunk runs the first chunk's profiler again
        chunk = policy.sample(inputs, noise=noise).chunk
    L = policy.engine.spec.num_layers
    assert len(per_layer) == 2 * L and len(stacks) == 2
    assert chunk.scores is stacks[-1]
    assert all(ref() is None for ref in per_layer)


def test_scoring_group_bytes_must_be_a_non_negative_int():
    with pytest.raises(ValueError, match="scoring_group_bytes must be >= 0, got -1"):
        SparseConfig(core=2, anchors=1, scoring_group_bytes=-1)
    with pytest.raises(TypeError, match="scoring_group_bytes must be an int, got bool"):
        SparseConfig(core=2, anchors=1, scoring_group_bytes=True)


def test_scoring_groups_by_default_only_with_cuda_graphs(monkeypatch):
    """scoring_group_bytes=None groups small layers where CUDA graphs record the
    steps (the held keys are pool scratch there) and nowhere else; an int means
    that budget for layers of any size on every backend; the engine's full
    step gets what its resolved backend calls for."""
    from sparse_wam_rt.pilot.config import AUTO_SCORING_GROUP_BYTES, AUTO_SCORING_GROUP_LAYER_BYTES
    auto, fixed = SparseConfig(core=2, anchors=1), SparseConfig(core=2, anchors=1, scoring_group_bytes=4096)
    assert auto.scoring_group_bytes is None
    for backend in ("graphs", "compile+graphs"):
        assert auto.scoring_groups(backend) == (AUTO_SCORING_GROUP_BYTES, AUTO_SCORING_GROUP_LAYER_BYTES)
    for backend in ("eager", "compile"):
        assert auto.scoring_groups(backend) == (0, None)
    for backend in ("eager", "graphs"):
        assert fixed.scoring_groups(backend) == (4096, None)
    for unresolved in ("auto", "cuda"):  # the engine must pass its resolved backend
        with pytest.raises(ValueError, match="scoring_groups needs a resolved backend"):
            auto.scoring_groups(unresolved)
    seen = []
    real_init = ProfiledStep.__init__

    def spy(self, *args, **kwargs):
        real_init(self, *args, **kwargs)
        seen.append((self.profiler.group_bytes, self.profiler.group_layer_bytes))
    monkeypatch.setattr(ProfiledStep, "__init__", spy)
    for cfg, want in ((auto, (0, None)), (fixed, (4096, None))):
        policy = make_policy("tiny", num_steps=2, scoring_group_bytes=cfg.scoring_group_bytes)
        assert policy.engine.backend == "eager"
        inputs, noise = inputs_and_noise(policy)
        policy.sample(inputs, noise=noise)
        assert seen[-1] == want


def _layer_inputs(g, B, Nh, Nkv, H, N, d, dtype=torch.float32):
    q = torch.randn(B, Nh, H, d, generator=g).to(dtype)
    k = torch.randn(B, Nkv, N, d, generator=g).to(dtype)
    lse = (torch.randn(B, Nh, H, generator=g) + 4.0).float()
    return q, k, lse


@pytest.mark.parametrize("group_layers", [2, 3, 7])
def test_grouped_scoring_gives_the_per_layer_scores_with_fewer_launches(monkeypatch, group_layers):
    """Layers scored together (inputs stacked along the batch) give exactly the
    per-layer scores; a launch takes layers until their keys reach the byte
    budget, the last launch the rest, and a layer whose shapes differ (here
    layer 4's inputs in float16, its keys a non-contiguous view) starts a launch
    of its own."""
    g = torch.Generator().manual_seed(11)
    B, Nh, Nkv, H, F, Ns, d, L = 2, 4, 2, 6, 3, 5, 8, 7
    alpha = torch.rand(F, H // F, generator=g) + 0.1
    alpha = alpha / alpha.sum(1, keepdim=True)
    layers = [_layer_inputs(g, B, Nh, Nkv, H, F * Ns, d) for _ in range(L)]
    wide = torch.randn(B, Nkv, F * Ns + 4, d, generator=g).half()
    layers[4] = (layers[4][0].half(), wide[:, :, 2:2 + F * Ns], layers[4][2])
    scale = d ** -0.5
    want = torch.stack([ops.action_future_scores(q, k, lse, alpha, scale=scale) for q, k, lse in layers], 1)

    batches = []
    real = ops.action_future_scores
    monkeypatch.setattr(ops, "action_future_scores",
                        lambda q, *a, **kw: batches.append(q.shape[0]) or real(q, *a, **kw))
    layer_bytes = layers[0][1].numel() * 4
    profiler = ScoreProfiler(alpha, L, B, group_bytes=group_layers * layer_bytes)
    for l, (q, k, lse) in enumerate(layers):
        profiler.record(l, q, k, lse, scale)
    got = profiler.scores()
    assert torch.equal(got, want)
    # Launches: layers 0-3 in groups of group_layers, layer 4 alone (its own shapes), then 5-6.
    per_group = {2: [2, 2, 1, 2], 3: [3, 1, 1, 2], 7: [4, 1, 2]}[group_layers]
    assert batches == [B * n for n in per_group]
    # A size limit per layer: float16 layers (half the bytes) with float32 ones
    # at 2 and 3. Under the limit the float32 layers are scored one by one and
    # close the group before them; without it they are grouped together.
    mixed = [(q.half(), k.half(), lse) if l not in (2, 3) else (q, k, lse) for l, (q, k, lse) in enumerate(layers)]
    for layer_limit, want_batches in ((layer_bytes // 2, [2, 1, 1, 3]), (None, [2, 2, 3])):
        batches.clear()
        limited = ScoreProfiler(alpha, L, B, group_bytes=1 << 30, group_layer_bytes=layer_limit)
        for l, (q, k, lse) in enumerate(mixed):
            limited.record(l, q, k, lse, scale)
        got = limited.scores()
        assert batches == [B * n for n in want_batches]
        assert torch.equal(got, torch.stack([ops.action_future_scores(q, k, lse, alpha, scale=scale)
                                             for q, k, lse in mixed], 1))
    with pytest.raises(RuntimeError, match="layer 1 profiled twice"):
        profiler.reset(alpha)
        profiler.record(1, *layers[1], scale)
        profiler.record(1, *layers[1], scale)
    for outside in (-1, L):
        with pytest.raises(ValueError, match=rf"layer {outside} is outside \[0, {L}\): the adapter's "
                                             "AttentionSpec.num_layers must count every attention site"):
            profiler.reset(alpha)
            profiler.record(outside, *layers[0], scale)


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(
    not torch.cuda.is_available(), reason="needs a GPU"))])
def test_grouped_scoring_leaves_sparse_chunks_unchanged(device):
    """A whole sparse chunk with every layer scored in one launch: the same
    scores, selection and latents as one launch per layer (on a GPU, with the
    full step replayed as a CUDA graph)."""
    backend = "graphs" if device == "cuda" else "eager"
    want = make_policy("tiny", keep_scores=True, backend=backend, scoring_group_bytes=0)
    grouped = make_policy("tiny", keep_scores=True, backend=backend, scoring_group_bytes=1 << 30)
    inputs, noise = inputs_and_noise(want)
    if device == "cuda":
        for p in (want, grouped):
            p.model.cuda()
        inputs = WAMInputs(inputs.observation.cuda(), inputs.text.cuda())
        noise = tuple(n.cuda() for n in noise)
    ref = want.sample(inputs, noise=noise)
    got = grouped.sample(inputs, noise=noise)
    assert grouped.engine.config.scoring_group_bytes == 1 << 30
    assert torch.equal(got.chunk.scores, ref.chunk.scores) and torch.equal(got.selection, ref.selection)
    assert torch.equal(got.actions, ref.actions) and torch.equal(got.future_latents, ref.future_latents)


# -- schedule and profiling -------------------------------------------------------------

@pytest.mark.parametrize("full_steps", [(0,), (0, 2)])
def test_scorer_runs_once_per_full_step_in_every_layer(monkeypatch, full_steps):
    calls = {"scores": 0, "select": 0}
    real_scores, real_select = ops.action_future_scores, ops.select_tokens

    def count_scores(*a, **k):
        calls["scores"] += 1
        return real_scores(*a, **k)

    def count_select(*a, **k):
        calls["select"] += 1
        return real_select(*a, **k)
    monkeypatch.setattr(ops, "action_future_scores", count_scores)
    monkeypatch.setattr(ops, "select_tokens", count_select)
    policy = make_policy("tiny", full_steps=full_steps, num_steps=4)
    inputs, noise = inputs_and_noise(policy)
    out = policy.sample(inputs, noise=noise)
    L = policy.engine.spec.num_layers
    assert out.chunk.full_steps == full_steps
    assert calls == {"scores": L * len(full_steps), "select": len(full_steps)}
    policy.sample_dense(inputs, noise=noise)  # the baseline never profiles
    assert calls["scores"] == L * len(full_steps)
    policy.sample(inputs, noise=noise)        # a new chunk profiles again
    assert calls["scores"] == 2 * L * len(full_steps)


def test_sigmas_follow_the_shifted_schedule():
    s = flow_matching_sigmas(4, 5.0).double()
    t = torch.tensor([1.0, 0.75, 0.5, 0.25, 0.0], dtype=torch.float64)
    assert torch.allclose(s, 5 * t / (1 + 4 * t), atol=1e-7)
    assert s[0] == 1 and s[-1] == 0 and (s[1:] < s[:-1]).all()


@pytest.mark.parametrize("name", ["tiny", "cosmos3-edge"])
def test_engine_scores_equal_reference_on_captured_qk(name):
    policy = make_policy(name, keep_scores=True)
    inputs, noise = inputs_and_noise(policy)
    with torch.inference_mode():
        chunk = policy.engine.run_chunk(inputs, noise, capture=True)  # a diagnostic forward that keeps q/k/lse
        production = policy.engine.run_chunk(inputs, noise)  # the full step the timed path runs
    captured = chunk.captures[0]
    alpha = policy.engine.alpha("cpu")
    for layer, c in captured.items():
        ref = reference.action_future_scores(c["q_act"], c["k_fut"], c["lse"], alpha, scale=c["scale"])
        assert torch.allclose(chunk.scores[:, layer], ref, rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(production.scores, chunk.scores, rtol=1e-6, atol=1e-9)
    assert torch.equal(production.selection, chunk.selection)
    mass = chunk.scores.sum(-1)
    assert (mass > 0).all() and (mass <= 1 + 1e-5).all()   # attention mass, not a distribution


def test_the_selection_settings_and_query_weights_reach_the_engine():
    policy = make_policy("tiny", informative_layers=1, cv_penalty=0.0, query_weights="uniform")
    eng, layout = policy.engine, policy.engine.layout
    F, G = layout.future_frames, layout.action_horizon // layout.future_frames
    uniform = torch.full((F, G), 1.0 / G)
    assert torch.equal(eng.alpha("cpu"), uniform)
    inputs, noise = inputs_and_noise(policy)
    with torch.inference_mode():
        captured = eng.run_chunk(inputs, noise, capture=True).captures[0]
        production = eng.run_chunk(inputs, noise)
    for layer, c in captured.items():
        want = reference.action_future_scores(c["q_act"], c["k_fut"], c["lse"], uniform, scale=c["scale"])
        torch.testing.assert_close(production.scores[:, layer], want, rtol=1e-5, atol=1e-7)
    c = policy.config
    want = reference.select_tokens(production.scores, core=c.core, anchors=c.anchors, informative_layers=1,
                                   cv_penalty=0.0)
    assert torch.equal(production.selection, want)
    # The settings matter on this input: the defaults would select otherwise.
    assert not torch.equal(want, reference.select_tokens(production.scores, core=c.core, anchors=c.anchors))


def _materialised(layout, q, k, v, scale):
    """Masked full attention and LSE from the materialised (B, Nh, N, N) logits."""
    rep = q.shape[1] // k.shape[1]
    kk, vv = k.repeat_interleave(rep, 1).double(), v.repeat_interleave(rep, 1).double()
    logits = (q.double() @ kk.transpose(-1, -2)) * scale
    logits = logits.masked_fill(~layout.visibility_mask(), float("-inf"))
    return torch.softmax(logits, -1) @ vv, torch.logsumexp(logits, -1)


LAYOUTS = {
    "fastwam": TokenLayout((Segment("obs", 6), Segment("future", 12, "future"), Segment("action", 8, "action")),
                           2, 6, {"obs": ("obs",), "future": ("obs", "future"), "action": ("obs", "future", "action")}),
    "prefix+full": TokenLayout((Segment("text", 3), Segment("obs", 6), Segment("future", 12, "future"),
                                Segment("action", 8, "action")), 2, 6,
                               {"text": ("text",), **{n: ("text", "obs", "future", "action")
                                                      for n in ("obs", "future", "action")}}),
    "actions-first": TokenLayout((Segment("act", 8, "action"), Segment("obs", 6), Segment("fut", 12, "future")),
                                 2, 6, {"act": ("act", "obs", "fut"), "obs": ("obs",), "fut": ("obs", "fut")}),
    "gapped": TokenLayout((Segment("obs", 6), Segment("future", 12, "future"), Segment("state", 2),
                           Segment("action", 8, "action")), 2, 6,
                          {"obs": ("obs", "state"), "future": ("obs", "future"), "state": ("state",),
                           "action": ("obs", "future", "action")}),
    # Key-only segments: queries in query coordinates, keys of every segment.
    "fastwam-cached": TokenLayout((Segment("obs", 6, key_only=True), Segment("future", 12, "future"),
                                   Segment("action", 8, "action")), 2, 6,
                                  {"obs": ("obs",), "future": ("obs", "future"),
                                   "action": ("obs", "future", "action")}),
    "cached-between": TokenLayout((Segment("act", 8, "action"), Segment("text", 3, key_only=True),
                                   Segment("obs", 6, key_only=True), Segment("fut", 12, "future")), 2, 6,
                                  {"act": ("act", "obs", "fut"), "text": ("text",), "obs": ("text", "obs"),
                                   "fut": ("text", "obs", "fut")}),
}


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_block_attention_and_lse_match_materialised_attention(name):
    layout = LAYOUTS[name]
    g = torch.Generator().manual_seed(3)
    B, nb, Nh, Nkv, d = 2, 2, 4, 2, 8
    q = torch.randn(B * nb, Nh, layout.query_total, d, generator=g)
    k, v = (torch.randn(B * nb, Nkv, layout.total, d, generator=g) for _ in range(2))
    scale = d ** -0.5
    alpha = ops.query_weights(4).expand(2, 4).contiguous()
    profiler = ScoreProfiler(alpha, 1, B, capture=True)
    out = LayoutAttention(layout, scale, profiler)(0, q, k, v)
    want_out, want_lse = _materialised(layout, q, k, v, scale)
    assert out.shape == q.shape and torch.allclose(out.double(), want_out, atol=1e-5)
    a0, a1 = layout.query_bounds(layout.action.name)
    got_lse = profiler.captured[0]["lse"]
    assert got_lse.shape == (B, Nh, 8)
    assert torch.allclose(got_lse.double(), want_lse[:B, :, a0:a1], atol=1e-5)
    # and the scores equal the ones read off the materialised probabilities
    f0, f1 = layout.bounds(layout.future.name)
    probs = torch.exp((q.double() @ k.repeat_interleave(2, 1).double().transpose(-1, -2)) * scale
                      - want_lse[..., None])[:B, :, a0:a1, f0:f1]
    own = torch.stack([probs[:, :, f * 4:(f + 1) * 4, f * 6:(f + 1) * 6] for f in range(2)], 2)
    want_scores = (own * alpha.double()[None, None, :, :, None]).sum((1, 3)) / Nh
    assert torch.allclose(profiler.scores()[:, 0].double(), want_scores, atol=1e-6)


def test_query_blocks_are_unmasked_calls_over_contiguous_keys():
    blocks = plan_query_blocks(LAYOUTS["fastwam"])
    assert [(b.rows, b.keys, b.action_rows) for b in blocks] == [
        ((0, 6), ((0, 6),), None), ((6, 18), ((0, 18),), None), ((18, 26), ((0, 26),), (0, 8))]
    gapped = plan_query_blocks(LAYOUTS["gapped"])
    assert gapped[0].keys == ((0, 6), (18, 20))  # gathered into one unmasked call
    # Key-only segments run no queries: rows in query coordinates, keys in the sequence's.
    assert [(b.rows, b.keys, b.action_rows) for b in plan_query_blocks(LAYOUTS["fastwam-cached"])] == [
        ((0, 12), ((0, 18),), None), ((12, 20), ((0, 26),), (0, 8))]
    assert [(b.rows, b.keys, b.action_rows) for b in plan_query_blocks(LAYOUTS["cached-between"])] == [
        ((0, 8), ((0, 8), (11, 29)), (0, 8)), ((8, 20), ((8, 29),), None)]


def test_layout_attention_takes_queries_of_the_computed_segments_only():
    layout = LAYOUTS["fastwam-cached"]
    attend = LayoutAttention(layout, 0.5)
    k = v = torch.randn(1, 2, layout.total, 8)
    with pytest.raises(ValueError, match=r"q/k/v must have 20/26/26 tokens .*obs 6 \(keys only\).*got 26/26/26"):
        attend(0, torch.randn(1, 2, layout.total, 8), k, v)
    with pytest.raises(ValueError, match=r"got 20/20/20"):
        attend(0, *(torch.randn(1, 2, 20, 8) for _ in range(3)))
    mask = layout.visibility_mask()
    assert mask.shape == (20, 26) and not mask[:12, 18:].any() and mask[12:].all()


# -- batches and guidance ----------------------------------------------------------------

def test_selection_is_per_sample():
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy, batch=2)
    both = policy.sample(inputs, noise=noise)
    assert not torch.equal(both.selection[0], both.selection[1])
    first = WAMInputs(inputs.observation[:1], inputs.text[:1])
    alone = policy.sample(first, noise=(noise[0][:1], noise[1][:1]))
    assert torch.equal(alone.selection[0], both.selection[0])
    assert torch.allclose(alone.actions[0], both.actions[0], atol=1e-5)


def test_guidance_branches_are_batched_and_combined():
    policy = make_policy("tiny", num_steps=2)
    assert policy.sampler.guidance_scale == 2.0
    inputs, noise = inputs_and_noise(policy, batch=2)
    out = policy.sample(inputs, noise=noise, trace=True)
    model, w = policy.model, policy.sampler.guidance_scale
    sigma = torch.ones(2)
    with torch.inference_mode():
        v_c = model(inputs, noise[0], noise[1], sigma)
        v_u = model(WAMInputs(inputs.observation, torch.zeros_like(inputs.text)), noise[0], noise[1], sigma)
    for got, c, u in zip((out.chunk.records[0].v_future, out.chunk.records[0].v_action), v_c, v_u):
        assert torch.allclose(got, u + w * (c - u), atol=1e-5)


def test_initial_noise_ignores_torch_defaults_and_needs_a_cpu_generator():
    policy = make_policy("tiny")
    want = policy.engine.initial_noise(2, torch.Generator().manual_seed(5))
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        got = policy.engine.initial_noise(2, torch.Generator().manual_seed(5))
    finally:
        torch.set_default_dtype(old)
    assert all(g.dtype == torch.float32 and torch.equal(g, w) for g, w in zip(got, want))
    if torch.cuda.is_available():
        with pytest.raises(ValueError, match="must be a CPU torch.Generator"):
            policy.engine.initial_noise(1, torch.Generator(device="cuda"))


def test_flow_matching_sigmas_check_their_arguments():
    for T, s in ((4, 5.0), (1, 5.0), (7, 0.5)):
        t = 1.0 - torch.arange(T + 1, dtype=torch.float64) / T
        torch.testing.assert_close(flow_matching_sigmas(T, s), (s * t / (1 + (s - 1) * t)).float(), rtol=0, atol=0)
    with pytest.raises(ValueError, match="num_steps must be >= 1, got 0"):
        flow_matching_sigmas(0, 5.0)
    with pytest.raises(TypeError, match="num_steps must be an int, got float"):
        flow_matching_sigmas(2.0, 5.0)
    for shift in (0.0, -1.0, math.inf, math.nan):
        with pytest.raises(ValueError, match="shift must be finite and > 0"):
            flow_matching_sigmas(4, shift)


# -- measures ------------------------------------------------------------------------------

def test_overlap_measures():
    p = torch.tensor([0.5, 0.5, 0.0])
    assert overlap(p, p) == 1 and overlap(p, torch.tensor([0.0, 0.0, 1.0])) == 0
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy)
    diag = policy.profile_steps(inputs, noise=noise)
    assert len(diag.step_scores) == policy.sampler.num_steps
    step, frame = cross_step_overlap(diag.step_scores, 2), cross_frame_overlap(diag.step_scores, 2)
    assert 0 < step <= 1 and 0 < frame <= 1
    same = [diag.step_scores[0]] * 2
    assert math.isclose(cross_step_overlap(same, 2), 1.0, rel_tol=1e-9)
    maps = core_score_maps(diag.step_scores[0], 2)
    assert maps.shape == (2, 2, policy.layout.tokens_per_frame)


def test_overlaps_on_maps_with_known_answers():
    one_hot = torch.zeros(1, 1, 2, 4)
    one_hot[0, 0, 0, 0] = one_hot[0, 0, 1, 3] = 1.0  # the two frames on disjoint tokens
    assert cross_frame_overlap([one_hot], 1) == 0.0
    half, shifted = torch.zeros(1, 1, 2, 4), torch.zeros(1, 1, 2, 4)
    half[0, 0, :, :2] = 0.5
    shifted[0, 0, :, 1:3] = 0.5  # one token of two shared
    assert math.isclose(cross_step_overlap([half, shifted], 1), 0.5)


# -- no host synchronisation in the sparse step ------------------------------------------

@pytest.mark.parametrize("kind", ["sparse", "full", "full-selecting", "dense"])
def test_every_step_is_a_graph_capturable_function_of_tensors(kind):
    """fullgraph tracing fails on .item(), host syncs, data-dependent branches
    and Python it cannot follow; each step kind must trace whole (the dynamo
    frontend only: backend="eager", no code generation)."""
    from sparse_wam_rt.pilot.engine import DenseStep, ProfiledStep

    policy = make_policy("fastwam-joint", core=3, anchors=2)
    inputs, noise = inputs_and_noise(policy)
    eng = policy.engine
    torch._dynamo.reset()
    with torch.inference_mode():
        chunk = eng.run_chunk(inputs, noise)
        ctx = eng.adapter.prepare(inputs, unconditional=False)
        sigma = torch.tensor(0.5)
        if kind == "sparse":
            step = eng.build_sparse_step(ctx, chunk.selection)
            args = step.inputs(noise[0], noise[1], sigma, torch.zeros_like(noise[0]))
        elif kind.startswith("full"):
            selecting = dict(select=eng.select, keep_scores=False) if kind == "full-selecting" else {}
            step = ProfiledStep(eng.adapter, ctx, eng.dense_attention, eng.sampler, eng.spec.num_layers, 1,
                                **selecting)
            args = step.inputs(noise[0], noise[1], sigma, eng.alpha("cpu"))
        else:
            step = DenseStep(eng.adapter, ctx, eng.dense_attention, eng.sampler)
            args = step.inputs(noise[0], noise[1], sigma)
        eager = step.fn(*args)
        traced = torch.compile(step.fn, backend="eager", fullgraph=True, dynamic=False)(*args)
    assert len(eager) == len(traced)
    assert all(torch.equal(a, b) for a, b in zip(eager, traced))


# -- validation before any compute -----------------------------------------------------------

@pytest.fixture
def no_compute(monkeypatch):
    """Any model forward during the test is a failure."""
    def boom(*a, **k):
        raise AssertionError("a forward ran before validation failed")
    monkeypatch.setattr(JointWAMAdapter, "forward", boom)
    monkeypatch.setattr(JointWAMAdapter, "prepare", boom)


def test_budgets_over_ns_raise_before_compute(no_compute):
    model = build_model(get_preset("tiny"))
    with pytest.raises(ValueError, match=r"core \+ anchors = 90 \+ 10 = 100 exceeds tokens per frame Ns = 96"):
        enable(model, SparseConfig(core=90, anchors=10))


def test_h_not_divisible_by_f_raises_before_compute(no_compute):
    model = build_model(get_preset("tiny").replace(action_horizon=10, future_frames=4, num_layers=1))
    with pytest.raises(ValueError, match=r"H = 10 .* divisible by the number of future frames F = 4"):
        enable(model, SparseConfig(core=4, anchors=2))


@pytest.mark.parametrize("kw,exc,match", [
    (dict(core=0, anchors=0), ValueError, r"core \+ anchors must be >= 1 .* got 0 \+ 0"),
    (dict(informative_layers=0), ValueError, "SparseConfig.informative_layers must be >= 1, got 0"),
    (dict(cv_penalty=float("nan")), ValueError, "cv_penalty must be finite and >= 0, got nan"),
    (dict(cv_penalty=float("inf")), ValueError, "cv_penalty must be finite and >= 0, got inf"),
    (dict(cv_penalty=True), TypeError, "cv_penalty must be a float, got bool"),
    (dict(full_steps=(0, -1)), ValueError, r"full_steps must be non-negative ints, got \(0, -1\)"),
    (dict(query_weights="gauss"), ValueError, "query_weights must be 'central', 'uniform' or a tensor, got 'gauss'"),
    (dict(query_weights=[1.0, 2.0]), TypeError, "query_weights must be a str or a tensor, got list"),
    (dict(full_steps="0"), TypeError, r"full_steps must be a sequence of step indices, e.g. \(0,\), got '0'"),
    (dict(core=2.0), TypeError, "SparseConfig.core must be an int, got float 2.0"),
    (dict(anchors=-1), ValueError, "SparseConfig.anchors must be >= 0, got -1"),
])
def test_sparse_config_refuses_bad_fields(kw, exc, match):
    with pytest.raises(exc, match=match):
        SparseConfig(**{"core": 1, "anchors": 1, **kw})


def test_engine_level_bad_inputs_name_what_is_wrong():
    model = build_model(get_preset("tiny"))
    for weights in (torch.tensor([1.0, -1.0] * 4), torch.full((8,), float("nan")), torch.zeros(2, 8)):
        with pytest.raises(ValueError, match="query_weights must be finite, non-negative, and every row"):
            enable(model, SparseConfig(core=4, anchors=2, query_weights=weights))
    with pytest.raises(ValueError, match="SamplerConfig.num_steps must be >= 1, got 0"):
        SamplerConfig(num_steps=0)
    with pytest.raises(TypeError, match="adapter must be a sparse_wam_rt.adapters.WAMAdapter, got Linear"):
        enable(model, SparseConfig(core=4, anchors=2), adapter=torch.nn.Linear(1, 1))
    policy = make_policy("tiny")
    inputs, (x_f, x_a) = inputs_and_noise(policy, batch=1)
    with pytest.raises(ValueError, match=r"noise\[1\] \(actions\) must have shape \(B, H, A\) = \(1, 16, 4\), got \(1, 15, 4\)"):
        policy.sample(inputs, noise=(x_f, x_a[:, 1:]))
    with pytest.raises(ValueError, match="mode must be one of"):
        policy.engine.run_chunk(inputs, (x_f, x_a), mode="fast")
    with pytest.raises(TypeError, match="generator must be a torch.Generator, got int"):
        policy.sample(inputs, generator=3)
    for batch, exc, match in ((0, ValueError, "must be >= 1, got 0"), (-1, ValueError, "must be >= 1, got -1"),
                              (True, TypeError, "must be an int, got bool True"),
                              (1.0, TypeError, "must be an int, got float 1.0")):
        with pytest.raises(exc, match=f"initial_noise: batch {match}"):
            policy.engine.initial_noise(batch)
    assert policy.engine.initial_noise(np.int64(2))[0].shape[0] == 2
    with pytest.raises(ValueError, match=r"noise\[0\] is a meta tensor"):
        policy.sample(inputs, noise=(x_f.to("meta"), x_a))
    with pytest.raises(TypeError, match="sample: sparse must be a bool, got str"):
        policy.sample(inputs, noise=(x_f, x_a), sparse="no")
    with pytest.raises(TypeError, match="initial_noise: generator must be a torch.Generator, got int"):
        policy.engine.initial_noise(1, 0)
    empty = WAMInputs(*(t[:0] if isinstance(t, torch.Tensor) else t for t in vars(inputs).values()))
    with pytest.raises(ValueError, match="conditions have batch 0: a chunk needs at least one sample"):
        policy.sample(empty)


def test_an_adapter_that_breaks_its_contract_is_named(monkeypatch):
    from sparse_wam_rt.pilot.engine import PilotEngine

    policy = make_policy("tiny")
    adapter, engine = policy.engine.adapter, policy.engine
    with pytest.raises(TypeError, match="config must be a SparseConfig, got dict"):
        PilotEngine(adapter, {}, engine.sampler)
    with pytest.raises(TypeError, match="sampler must be a SamplerConfig, got NoneType"):
        PilotEngine(adapter, engine.config, None)
    inputs, noise = inputs_and_noise(policy, batch=1)
    prepare, forward = adapter.prepare, adapter.forward
    monkeypatch.setattr(adapter, "prepare", lambda c, **kw: prepare(c, unconditional=False))  # drops a branch
    with pytest.raises(ValueError, match=r"JointWAMAdapter.prepare\(\) returned batch 1, expected B \* branches = 1 \* 2"):
        policy.sample(inputs, noise=noise)
    monkeypatch.setattr(adapter, "prepare", prepare)
    monkeypatch.setattr(adapter, "forward", lambda *a: (lambda f, v: (f[:, 1:], v))(*forward(*a)))
    with pytest.raises(ValueError, match="JointWAMAdapter.forward returned velocities of shapes"):
        policy.sample(inputs, noise=noise)


def test_other_invalid_settings_raise_clear_errors(no_compute):
    model = build_model(get_preset("tiny"))
    with pytest.raises(ValueError, match="unknown preset 'nope'"):
        SparseConfig.for_preset("nope")
    with pytest.raises(ValueError, match="must contain step 0"):
        SparseConfig(core=4, anchors=2, full_steps=(1,))
    with pytest.raises(ValueError, match=r"steps \[7\] beyond the 4 denoising steps"):
        enable(model, SparseConfig(core=4, anchors=2, full_steps=(0, 7)))
    with pytest.raises(ValueError, match=r"query_weights must have shape \(G,\) = \(8,\) or \(F, G\) = \(2, 8\)"):
        enable(model, SparseConfig(core=4, anchors=2, query_weights=torch.ones(3)))
    with pytest.raises(TypeError, match="SparseConfig.core must be an int"):
        SparseConfig(core=2.5, anchors=1)
    with pytest.raises(TypeError, match="no adapter for Linear"):
        enable(torch.nn.Linear(2, 2), SparseConfig(core=1, anchors=0))
    policy = enable(model, SparseConfig(core=4, anchors=2))
    inputs = WAMInputs(torch.zeros(1, 96, 16), torch.zeros(1, 8, 32))
    with pytest.raises(ValueError, match=r"noise\[0\] \(future latents\) must have shape \(B, F\*Ns, C\) = \(1, 192, 16\)"):
        policy.sample(inputs, noise=(torch.zeros(1, 190, 16), torch.zeros(1, 16, 4)))
    no_text = build_model(get_preset("tiny").replace(text_mode="none", text_tokens=0, text_dim=0, guidance_scale=1.0))
    with pytest.raises(ValueError, match="guidance_scale = 2.0, but JointWAMAdapter has no condition to drop"):
        enable(no_text, SparseConfig(core=4, anchors=2), sampler=SamplerConfig(num_steps=4, guidance_scale=2.0))
    enable(no_text, SparseConfig(core=4, anchors=2), sampler=SamplerConfig(num_steps=4))  # no guidance: fine
    with pytest.raises(TypeError, match=r"noise must be a pair of tensors .* got Tensor"):
        policy.sample(inputs, noise=torch.zeros(1, 192, 16))
    with pytest.raises(TypeError, match=r"noise\[1\] must be a floating-point tensor, got int64"):
        policy.sample(inputs, noise=(torch.randn(1, 192, 16), torch.randint(0, 3, (1, 16, 4))))
    with pytest.raises(TypeError, match=r"SparseConfig.full_steps must be a sequence of step indices, e.g. \(0,\), got 0"):
        SparseConfig(core=4, anchors=2, full_steps=0)
    for field, value, exc, match in (
            ("shift", float("inf"), ValueError, "shift must be finite and > 0, got inf"),
            ("shift", 0, ValueError, "shift must be finite and > 0, got 0.0"),
            ("shift", True, TypeError, "shift must be a float, got bool True"),
            ("shift", "2", TypeError, "shift must be a float, got str '2'"),
            ("num_steps", 2.0, TypeError, "num_steps must be an int, got float 2.0"),
            ("guidance_scale", float("nan"), ValueError, "guidance_scale must be finite and >= 0, got nan")):
        with pytest.raises(exc, match=f"SamplerConfig.{match}"):
            SamplerConfig(**{"num_steps": 4, field: value})


class _Integral:
    """An integer type that is not int (as NumPy's are): registered as numbers.Integral."""

    def __init__(self, v):
        self.v = v

    def __int__(self):
        return self.v

    __index__ = __int__

    def __lt__(self, other):
        return self.v < other


__import__("numbers").Integral.register(_Integral)


def test_settings_take_any_integral_and_store_plain_numbers():
    c = SparseConfig(core=_Integral(4), anchors=_Integral(2), informative_layers=_Integral(3),
                     full_steps=(_Integral(0), 2), scoring_group_bytes=_Integral(0))
    assert (c.core, c.anchors, c.informative_layers, c.full_steps, c.scoring_group_bytes) == (4, 2, 3, (0, 2), 0)
    assert all(type(v) is int for v in (c.core, c.anchors, c.informative_layers, c.scoring_group_bytes, *c.full_steps))
    assert c == SparseConfig(core=4, anchors=2, informative_layers=3, full_steps=(0, 2), scoring_group_bytes=0)
    s = SamplerConfig(num_steps=_Integral(4), shift=2, guidance_scale=1)
    assert (type(s.num_steps), type(s.shift), type(s.guidance_scale)) == (int, float, float)
    assert s == SamplerConfig(num_steps=4, shift=2.0)


def test_tensor_query_weights_are_checked_frozen_and_compared_by_value():
    w = torch.tensor([1.0, 2.0, 2.0, 1.0])
    a, b = SparseConfig(core=4, anchors=2, query_weights=w), SparseConfig(core=4, anchors=2, query_weights=w.clone())
    assert a == b and hash(a) == hash(b) and len({a, b}) == 1
    assert a != SparseConfig(core=4, anchors=2, query_weights=w.flip(0) + 1) and a != SparseConfig(core=4, anchors=2)
    w += 10  # the caller's tensor changes; the config keeps the weights it was given
    assert torch.equal(a.query_weights, torch.tensor([1.0, 2.0, 2.0, 1.0]))
    assert SparseConfig(core=4, anchors=2, query_weights=torch.tensor([1, 2, 2, 1])) == b  # integers: as float32
    for bad, exc, match in (
            (torch.tensor([1.0, -1.0, 1.0, 1.0]), ValueError, "finite, non-negative, and every row"),
            (torch.tensor([[1.0, 1.0], [0.0, 0.0]]), ValueError, "every row must have a positive sum"),
            (torch.ones(4, dtype=torch.bool), TypeError, "real floating or integer tensor, got bool"),
            (torch.ones(4, dtype=torch.complex64), TypeError, "real floating or integer tensor, got complex64"),
            (torch.ones(4, device="meta"), ValueError, "query_weights is a meta tensor"),
            (torch.ones(2, 2, 2), ValueError, r"shape \(G,\) or \(F, G\) with G >= 1, got \(2, 2, 2\)"),
            (torch.ones(0), ValueError, r"with G >= 1, got \(0,\)")):
        with pytest.raises(exc, match=f"SparseConfig.{match}" if match.startswith("query") else match):
            SparseConfig(core=4, anchors=2, query_weights=bad)


def test_paper_settings():
    for name, (kc, ks) in {"cosmos3-nano": (80, 104), "cosmos3-edge": (80, 104), "fastwam-joint": (19, 12)}.items():
        c = SparseConfig.for_preset(name)
        assert (c.core, c.anchors, c.informative_layers, c.cv_penalty, c.query_weights, c.full_steps) == (
            kc, ks, 6, 1.0, "central", (0,))
    alpha = SparseConfig.for_preset("fastwam-joint").query_weight_matrix(2, 16)
    assert torch.allclose(alpha[0, :4], torch.full((4,), 1 / 24)) and torch.allclose(alpha[0, 4:12], torch.full((8,), 1 / 12))
    assert torch.allclose(SparseConfig.for_preset("cosmos3-edge").query_weight_matrix(8, 4)[3],
                          torch.tensor([1, 2, 2, 1]) / 6)
    # the policy of a full-size preset validates (built on the meta device: no memory, no compute)
    with torch.device("meta"):
        from sparse_wam_rt.models import JointWAM
        big = JointWAM(get_preset("cosmos3-nano"))
    policy = enable(big)
    assert policy.packed_layout.total == 64 + 360 + 32 + 8 * 184
    assert policy.sampler == SamplerConfig(num_steps=4, shift=5.0, guidance_scale=3.0)


@pytest.mark.parametrize("native_gqa", [True, False])
def test_flash_lse_path_falls_back_to_repeated_kv_heads(monkeypatch, native_gqa):
    """The flash-LSE control flow, on the CPU with a stand-in for the flash op:
    a build whose flash kernel rejects GQA gets repeated k/v heads (and says so
    in the flag traced code reads); one that takes GQA keeps them unrepeated."""
    from sparse_wam_rt.pilot import profiling

    calls = []

    def fake_flash(q, k, v, scale, cond_rows, a0, a1):
        calls.append(k.shape[1])
        if k.shape[1] != q.shape[1] and not native_gqa:
            raise RuntimeError("number of heads in key/value must equal the query's")
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=scale, enable_gqa=True)
        return out, profiling.action_logsumexp(q[:cond_rows, :, a0:a1], k[:cond_rows], scale)

    monkeypatch.setattr(profiling, "_flash_capable", lambda q: True)
    monkeypatch.setattr(profiling, "_flash_with_lse", fake_flash)
    monkeypatch.setattr(profiling, "_flash_native_gqa", None)
    g = torch.Generator().manual_seed(9)
    q = torch.randn(2, 4, 12, 8, generator=g)
    k, v = (torch.randn(2, 2, 15, 8, generator=g) for _ in range(2))
    want = torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=0.3, enable_gqa=True)
    for _ in range(2):
        out, lse = profiling.attention_with_action_lse(q, k, v, scale=0.3, action_rows=(8, 12), cond_rows=1)
        torch.testing.assert_close(out, want)
        torch.testing.assert_close(lse, profiling.action_logsumexp(q[:1, :, 8:12], k[:1], 0.3))
    assert profiling._flash_native_gqa is native_gqa
    # Native: two calls with 2 kv heads. Rejected: one failed try, then 4 repeated heads twice.
    assert calls == ([2, 2] if native_gqa else [2, 4, 4])


def test_flash_lse_path_falls_back_per_head_dim_and_never_on_out_of_memory(monkeypatch):
    """An op that rejects one head dim sends that (dtype, head dim) to the
    fallback, with a warning, and no other; running out of memory is raised,
    not taken for an unsupported input (the fallback needs more memory)."""
    from sparse_wam_rt.pilot import profiling

    calls = []

    def fake_flash(q, k, v, scale, cond_rows, a0, a1):
        calls.append(q.shape[-1])
        if q.shape[-1] == 8:
            raise RuntimeError("flash attention does not support this head dim")
        if q.shape[-1] == 24:
            raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")
        out = torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=scale)
        return out, profiling.action_logsumexp(q[:cond_rows, :, a0:a1], k[:cond_rows], scale)

    monkeypatch.setattr(profiling, "_flash_capable",
                        lambda q: (q.dtype, q.shape[-1]) not in profiling._flash_unsupported)
    monkeypatch.setattr(profiling, "_flash_with_lse", fake_flash)
    monkeypatch.setattr(profiling, "_flash_unsupported", set())
    g = torch.Generator().manual_seed(4)

    def attend(d):
        q, k, v = (torch.randn(2, 3, 10, d, generator=g) for _ in range(3))
        out, lse = profiling.attention_with_action_lse(q, k, v, scale=0.4, action_rows=(6, 10), cond_rows=1)
        torch.testing.assert_close(out, torch.nn.functional.scaled_dot_product_attention(q, k, v, scale=0.4))
        torch.testing.assert_close(lse, profiling.action_logsumexp(q[:1, :, 6:10], k[:1], 0.4))

    with pytest.warns(RuntimeWarning, match="float32 and head dim 8"):
        attend(8)
    attend(8)  # no second try of the op
    attend(16)
    with pytest.raises(torch.OutOfMemoryError):
        attend(24)
    assert calls == [8, 16, 24]
    assert profiling._flash_unsupported == {(torch.float32, 8)}


# -- CUDA (skipped without a GPU and CUDA kernels): what the CPU cannot check --------------

cuda = pytest.mark.skipif(not (torch.cuda.is_available() and ops.cuda_kernels_built()),
                          reason="needs a CUDA device and the CUDA kernels")


@cuda
@pytest.mark.parametrize("name", ["fastwam", "prefix+full", "fastwam-cached", "cached-between"])
def test_cuda_flash_lse_matches_materialised_attention(monkeypatch, name):
    """bf16 on CUDA takes the flash op's own log-sum-exp (no separate LSE pass)."""
    from sparse_wam_rt.pilot import profiling

    def no_separate_pass(*args):
        raise AssertionError("the separate LSE pass ran: the flash path fell back")

    # The fallback would meet the same tolerances: make it fail instead.
    monkeypatch.setattr(profiling, "action_logsumexp", no_separate_pass)
    layout = LAYOUTS[name]
    g = torch.Generator().manual_seed(5)
    B, Nh, Nkv, d = 2, 4, 2, 64
    q = torch.randn(B, Nh, layout.query_total, d, generator=g).bfloat16()
    k, v = (torch.randn(B, Nkv, layout.total, d, generator=g).bfloat16() for _ in range(2))
    alpha = ops.query_weights(4).expand(2, 4).contiguous()
    profiler = ScoreProfiler(alpha.cuda(), 1, B, capture=True)
    out = LayoutAttention(layout, d ** -0.5, profiler)(0, q.cuda(), k.cuda(), v.cuda())
    want_out, want_lse = _materialised(layout, q.float(), k.float(), v.float(), d ** -0.5)
    a0, a1 = layout.query_bounds(layout.action.name)
    assert torch.allclose(profiler.captured[0]["lse"].cpu().double(), want_lse[:, :, a0:a1], atol=2e-3)
    assert torch.allclose(out.cpu().double(), want_out, atol=3e-2)


@cuda
def test_cuda_flash_gqa_probe_agrees_with_the_flash_op(monkeypatch):
    """The probe a compiling runner makes before tracing settles the flag
    once, as the flash op itself answers a GQA call, and draws no random numbers."""
    from sparse_wam_rt.pilot import profiling

    monkeypatch.setattr(profiling, "_flash_native_gqa", None)
    rng = torch.cuda.get_rng_state()
    native = profiling.probe_flash_native_gqa("cuda")
    assert native in (True, False) and profiling._flash_native_gqa is native
    assert torch.equal(torch.cuda.get_rng_state(), rng)  # the user's noise draws are not moved
    g = torch.Generator().manual_seed(12)
    q = torch.randn(2, 4, 24, 128, generator=g).bfloat16().cuda()
    k, v = (torch.randn(2, 2, 40, 128, generator=g).bfloat16().cuda() for _ in range(2))
    try:
        out, _ = profiling._flash_with_lse(q, k, v, 128 ** -0.5, 1, 16, 24)
    except RuntimeError:
        assert native is False
    else:
        assert native is True
        want = torch.nn.functional.scaled_dot_product_attention(q.float(), k.float(), v.float(), enable_gqa=True)
        assert torch.allclose(out.float(), want, atol=3e-2)

    def no_second_probe(*args):
        raise AssertionError("probed twice")

    monkeypatch.setattr(profiling, "_flash_with_lse", no_second_probe)
    assert profiling.probe_flash_native_gqa(torch.device("cuda")) is native


@cuda
def test_cuda_keep_all_and_no_host_sync_in_the_sparse_step():
    policy = keep_all("tiny", backend="graphs")  # the same kernels on both paths: keep-all is exact
    policy.model.cuda()
    inputs, noise = inputs_and_noise(policy)
    inputs = WAMInputs(inputs.observation.cuda(), inputs.text.cuda())
    noise = tuple(n.cuda() for n in noise)
    dense, sparse = policy.sample_dense(inputs, noise=noise), policy.sample(inputs, noise=noise)
    assert rel_err(sparse.actions, dense.actions) <= 1e-5
    assert rel_err(sparse.future_latents, dense.future_latents) <= 1e-5
    eng = policy.engine
    with torch.inference_mode():
        step = eng.build_sparse_step(eng.adapter.prepare(inputs, unconditional=True), sparse.selection)
        args = step.inputs(noise[0], noise[1], eng.sigmas("cuda")[1], torch.zeros_like(noise[0]))
        step.fn(*args)  # warm-up outside the check
        torch.cuda.synchronize()
        torch.cuda.set_sync_debug_mode("error")
        try:
            step.fn(*args)
        finally:
            torch.cuda.set_sync_debug_mode("default")
