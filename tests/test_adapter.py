"""Bring-your-own-WAM: the independently written TwinTowerWAM through its adapter,
the layout contract, and SdpaRouter."""

import gc

import pytest
import torch
import torch.nn.functional as F

from sparse_wam_rt.adapters import Segment, TokenContext, TokenLayout, TokenTensor, TwinTowerAdapter, SdpaRouter
from sparse_wam_rt.models.twin_tower import TwinTowerConfig, TwinTowerWAM
from sparse_wam_rt.pilot import SamplerConfig, SparseConfig, enable

from pilot_helpers import rel_err, take_the_graphs_path_on_the_cpu


def twin(core, anchors, steps=4, full_steps=(0,), seed=0):
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = TwinTowerWAM(TwinTowerConfig()).eval()
    config = SparseConfig(core=core, anchors=anchors, informative_layers=2, full_steps=full_steps)
    return enable(model, config, adapter=TwinTowerAdapter(model), sampler=SamplerConfig(num_steps=steps))


def data(policy, batch=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    c = policy.model.cfg
    return torch.randn(batch, c.frame_tokens, c.latent_dim, generator=g), policy.engine.initial_noise(batch, g)


def test_engine_dense_forward_equals_the_models_own_forward():
    policy = twin(4, 2)
    obs, (x_f, x_a) = data(policy)
    sigma = torch.full((2,), 0.6)
    with torch.inference_mode():
        own = policy.model(obs, x_f, x_a, sigma)            # its boolean-mask SDPA
        ctx = policy.adapter.prepare(obs, unconditional=False)
        via = policy.adapter.forward(ctx, x_f, x_a, sigma, policy.engine.dense_attention)
    for a, b in zip(via, own):
        assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("full_steps", [(0,), (0, 2)])
def test_keep_all_matches_dense_through_the_adapter(full_steps):
    ns = TwinTowerConfig().frame_tokens
    policy = twin(ns - 5, 5, full_steps=full_steps)
    obs, noise = data(policy)
    dense, sparse = policy.sample_dense(obs, noise=noise), policy.sample(obs, noise=noise)
    assert rel_err(sparse.actions, dense.actions) <= 1e-5
    assert rel_err(sparse.future_latents, dense.future_latents) <= 1e-5


def test_sparse_through_the_adapter():
    policy = twin(5, 3)
    c = policy.model.cfg
    assert policy.layout.names == ("act", "obs", "fut")
    assert policy.packed_layout.total == c.horizon + c.frame_tokens + c.frames * 8
    obs, noise = data(policy)
    out = policy.sample(obs, noise=noise, trace=True)
    assert out.selection.shape == (2, c.frames, 8)
    assert not torch.equal(out.selection[0], out.selection[1])
    dense = policy.sample_dense(obs, noise=noise)
    assert 0 < rel_err(out.actions, dense.actions) < 0.2
    assert out.chunk.scores.shape == (2, c.depth, c.frames, c.frame_tokens)


def test_the_declared_visibility_is_the_models_mask():
    policy = twin(4, 2)
    c = policy.model.cfg
    own = policy.model.joint_mask(c.horizon, c.frame_tokens, c.frames * c.frame_tokens)
    assert torch.equal(policy.layout.visibility_mask(), own)


def test_guidance_is_refused_for_a_model_without_conditions():
    policy = twin(4, 2)
    with pytest.raises(ValueError, match="guidance_scale = 2.0, but TwinTowerAdapter has no condition to drop"):
        enable(policy.model, policy.config, adapter=policy.adapter,  # at enable(): before any compute
               sampler=SamplerConfig(num_steps=2, guidance_scale=2.0))
    with pytest.raises(ValueError, match="TwinTowerWAM has no condition to drop"):  # the adapter's own check
        policy.adapter.prepare(data(policy)[0], unconditional=True)


# -- SdpaRouter ---------------------------------------------------------------------------

class Site(torch.nn.Module):
    def __init__(self, calls=1):
        super().__init__()
        self.calls = calls

    def forward(self, q):
        for _ in range(self.calls):
            q = F.scaled_dot_product_attention(q, q, q)
        return q


def test_sdpa_router_routes_only_inside_sites_and_only_inside_route():
    seen = []

    def attention(layer, q, k, v, scale=None):
        seen.append(layer)
        return torch.zeros_like(q)
    sites = [Site(), Site()]
    q = torch.randn(1, 2, 5, 4)
    want = F.scaled_dot_product_attention(q, q, q)
    router = SdpaRouter(sites)
    assert torch.equal(sites[0](q), want)  # the hooks are inert outside a route
    with router.route(attention):
        assert sites[1](q).eq(0).all() and sites[0](q).eq(0).all()
        outside = F.scaled_dot_product_attention(q, q, q)
    assert seen == [1, 0] and torch.equal(outside, want)
    assert torch.equal(sites[0](q), want) and seen == [1, 0]
    router.remove()
    assert not sites[0]._forward_pre_hooks and not sites[0]._forward_hooks
    with pytest.raises(RuntimeError, match="after remove"), router.route(attention):
        pass


def test_sdpa_router_needs_exactly_one_call_per_site_and_no_nesting():
    q = torch.randn(1, 1, 3, 4)
    for calls, message in ((2, "more than once"), (0, "made 0 scaled_dot_product_attention calls")):
        site = Site(calls=calls)
        router = SdpaRouter([site])
        with pytest.raises(RuntimeError, match=message):
            with router.route(lambda layer, q, k, v, scale=None: q):
                site(q)
        assert router.attention is None and router.active is None  # left clean after the error
    with pytest.raises(RuntimeError, match="do not nest"):
        with router.route(lambda *a, **k: a[1]), router.route(lambda *a, **k: a[1]):
            pass
    with pytest.raises(ValueError, match="sites: expected at least one"):
        SdpaRouter([])


def test_sdpa_router_compiles_whole():
    sites = [Site(), Site()]
    router = SdpaRouter(sites)

    def attention(layer, q, k, v, scale=None):
        return q * (layer + 2)

    def forward(q):
        with router.route(attention):
            for site in sites:
                q = site(q)
        return q
    q = torch.randn(1, 2, 5, 4)
    got = torch.compile(forward, fullgraph=True, dynamic=False)(q)
    assert torch.equal(got, q * 6) and torch.equal(forward(q), q * 6)
    assert router.attention is None


# -- the layout contract -------------------------------------------------------------------

def seg(name, n, role="context"):
    return Segment(name, n, role)


def test_layout_that_does_not_add_up_is_refused():
    with pytest.raises(ValueError, match=r"future segment 'fut' has 20 tokens, expected future_frames \* "
                                         r"tokens_per_frame = 3 \* 7 = 21"):
        TokenLayout((seg("act", 6, "action"), seg("fut", 20, "future")), 3, 7)
    with pytest.raises(ValueError, match="exactly one 'action' segment"):
        TokenLayout((seg("fut", 6, "future"),), 2, 3)
    with pytest.raises(ValueError, match="exactly one 'future' segment"):
        TokenLayout((seg("a", 6, "future"), seg("b", 6, "future"), seg("act", 2, "action")), 2, 3)
    with pytest.raises(ValueError, match="names must be unique"):
        TokenLayout((seg("x", 2), seg("x", 6, "future"), seg("act", 2, "action")), 2, 3)
    with pytest.raises(ValueError, match=r"no entry for segments \['obs'\]"):
        TokenLayout((seg("obs", 2), seg("fut", 6, "future"), seg("act", 2, "action")), 2, 3,
                    {"fut": ("fut",), "act": ("fut",)})
    with pytest.raises(ValueError, match="does not include the future segment"):
        TokenLayout((seg("fut", 6, "future"), seg("act", 2, "action")), 2, 3, {"fut": ("fut",), "act": ("act",)})
    with pytest.raises(ValueError, match=r"frame_grid \(\(2, 2\),\) covers 4 tokens, expected tokens_per_frame = 3"):
        TokenLayout((seg("fut", 6, "future"), seg("act", 2, "action")), 2, 3, frame_grid=((2, 2),))


def test_key_only_segments_are_context_that_sees_only_key_only_segments():
    with pytest.raises(ValueError, match=r"only a 'context' segment can be key_only .* got role 'future'"):
        Segment("fut", 6, "future", key_only=True)
    with pytest.raises(ValueError, match="key_only must be a bool, got 1"):
        Segment("obs", 6, key_only=1)
    obs, fut, act = Segment("obs", 3, key_only=True), seg("fut", 6, "future"), seg("act", 2, "action")
    with pytest.raises(ValueError, match=r"key-only segment 'obs' sees \['fut'\], which are not key-only"):
        TokenLayout((obs, fut, act), 2, 3, {"obs": ("obs", "fut"), "fut": ("obs", "fut"), "act": ("fut",)})
    with pytest.raises(ValueError, match=r"key-only segments \['obs'\] need a visibility"):
        TokenLayout((obs, fut, act), 2, 3)
    layout = TokenLayout((fut, obs, act), 2, 3, {"obs": ("obs",), "fut": ("obs", "fut"), "act": ("fut", "act")})
    assert (layout.total, layout.query_total, layout.key_only_names) == (11, 8, ("obs",))
    assert layout.bounds("act") == (9, 11) and layout.query_bounds("act") == (6, 8)
    with pytest.raises(KeyError, match="'obs' is key-only"):
        layout.query_bounds("obs")
    assert layout.describe() == "fut 2x3 | obs 3 (keys only) | act 2"
    packed = layout.with_tokens_per_frame(2)
    assert packed.segment("obs").key_only and (packed.total, packed.query_total) == (9, 6)
    want = torch.zeros(8, 11, dtype=torch.bool)
    want[:6, :9] = True  # fut sees fut and obs
    want[6:, :6] = want[6:, 9:] = True  # act sees fut and act
    assert torch.equal(layout.visibility_mask(), want)


class BadContextAdapter(TwinTowerAdapter):
    """Returns a per-token tensor one token short."""

    def prepare(self, obs, *, unconditional):
        ctx = super().prepare(obs, unconditional=unconditional)
        clean = ctx.tokens["clean"]
        return TokenContext({**ctx.tokens, "clean": TokenTensor(clean.data[:, 1:], clean.span)}, ctx.extras, ctx.batch)


def test_context_that_does_not_match_the_layout_is_refused_before_the_forward(monkeypatch):
    model = TwinTowerWAM().eval()
    adapter = BadContextAdapter(model)
    monkeypatch.setattr(BadContextAdapter, "forward", lambda *a: (_ for _ in ()).throw(AssertionError("ran")))
    policy = enable(model, SparseConfig(core=4, anchors=2, informative_layers=2), adapter=adapter,
                    sampler=SamplerConfig(num_steps=2))
    with pytest.raises(ValueError, match=r"tokens\['clean'\] must have its token axis at dim 1 with 80 tokens"):
        policy.sample(torch.zeros(1, model.cfg.frame_tokens, model.cfg.latent_dim))


def test_the_adapters_prepare_is_recorded_on_the_graphs_path(monkeypatch):
    """TwinTowerAdapter declares prepare capturable (its tables are built once
    per device): on the graphs path its context comes from the context runner,
    one executor across chunks, and chunks match eager ones."""
    policy = twin(5, 3)
    cases = [data(policy, seed=s) for s in (0, 1)]
    want = [policy.sample(obs, noise=noise) for obs, noise in cases]
    take_the_graphs_path_on_the_cpu(monkeypatch)
    got = [policy.sample(obs, noise=noise) for obs, noise in cases]
    for g, w in zip(got, want):
        assert torch.equal(g.selection, w.selection) and torch.equal(g.actions, w.actions)
    assert policy.engine.runners["context"].recorded == 1
    # The tables are built once: both chunks' contexts hold the same ones.
    assert len(policy.adapter._tables) == 1


@pytest.mark.parametrize("masked", [False, True])
def test_the_twin_tower_steps_compile_whole_and_match_eager(masked):
    """The router's hooks are registered once, with the adapter, so the model's
    own forward traces under torch.compile(fullgraph=True): no fallback. With
    the model's own mask passed to the layers (masked), its check reads the
    mask only eagerly; traced, it is shape and dtype checks."""
    from torch._dynamo.utils import counters

    policy = masking_policy(TwinTowerWAM().eval()) if masked else twin(5, 3)
    obs, noise = data(policy)
    want = policy.sample(obs, noise=noise)
    policy.engine.config = policy.engine.config.replace(backend="compile")  # raises where it cannot compile
    torch._dynamo.reset()
    counters.clear()
    got = policy.sample(obs, noise=noise)
    assert torch.equal(got.selection, want.selection) and rel_err(got.actions, want.actions) < 1e-5
    assert set(policy.engine.runners) == {"full", "sparse"}
    assert counters["stats"]["unique_graphs"] >= 2  # both steps traced, not run eagerly


def test_a_dropped_twin_tower_adapter_takes_its_hooks_off_the_model():
    model = TwinTowerWAM(TwinTowerConfig())
    attn = model.layers[0].attn
    first = TwinTowerAdapter(model)
    assert len(attn._forward_pre_hooks) == 1 and len(attn._forward_hooks) == 1
    second = TwinTowerAdapter(model)
    assert len(attn._forward_pre_hooks) == 2
    del first
    gc.collect()
    assert len(attn._forward_pre_hooks) == 1 and len(attn._forward_hooks) == 1
    assert second.router.hooked  # the live adapter keeps its own
    del second
    gc.collect()
    assert not attn._forward_pre_hooks and not attn._forward_hooks


@pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA graphs need a GPU")
def test_cuda_graphs_record_the_adapters_prepare_and_match_eager():
    policy = twin(5, 3)
    policy.model.cuda()
    cases = []
    for seed in (0, 1):  # two chunks in turn: a stale replay would give the other chunk's result
        obs, noise = data(policy, seed=seed)
        cases.append((obs.cuda(), tuple(n.cuda() for n in noise)))
    policy.engine.config = policy.engine.config.replace(backend="eager")
    wants = [policy.sample(obs, noise=noise) for obs, noise in cases]
    for backend in ("graphs", "compile+graphs"):
        policy.engine.config = policy.engine.config.replace(backend=backend)
        for _ in range(2):
            for (obs, noise), want in zip(cases, wants):
                got = policy.sample(obs, noise=noise)
                assert torch.equal(got.selection, want.selection)
                assert rel_err(got.actions, want.actions) < 1e-4
        assert policy.engine.runners["context"].recorded == 1
        assert all(run.captured for r in policy.engine.runners.values() for run in r._executors.values()), backend
    obs, noise = cases[0]
    want = wants[0]
    # Conditions of another dtype: the context is recorded again (its key holds
    # the dtype), and the steps that read it in place get recordings of their own.
    got = policy.sample(obs.double(), noise=noise)
    assert torch.equal(got.selection, want.selection) and rel_err(got.actions, want.actions) < 1e-4
    assert policy.engine.runners["context"].recorded == 2


# -- the adapter's declarations checked against the model ------------------------------------

class SpecAdapter(TwinTowerAdapter):
    """Declares another attention geometry than the model's."""

    def __init__(self, model, **change):
        super().__init__(model)
        self.change = change

    def attention_spec(self):
        import dataclasses
        return dataclasses.replace(super().attention_spec(), **self.change)


@pytest.mark.parametrize("change, message", [
    ({"head_dim": 16}, r"q has 4 heads of dim 12, the adapter's AttentionSpec says num_heads = 4, head_dim = 16"),
    ({"num_layers": 2}, r"attention site 2: layer index must be in \[0, 2\) \(AttentionSpec.num_layers = 2\)"),
    ({"num_heads": 2, "num_kv_heads": 2}, r"q has 4 heads of dim 12, the adapter's AttentionSpec says num_heads = 2"),
    # SDPA's default 12 ** -0.5 is what the model computes with; a spec that says otherwise is wrong
    ({"scale": 0.1}, r"attention site 0: the call's softmax scale 0.288675 differs from the adapter's "
                     r"AttentionSpec.scale = 0.1"),
])
def test_an_attention_spec_that_does_not_describe_the_model_is_refused(change, message):
    model = TwinTowerWAM().eval()
    c = model.cfg
    assert (c.heads, c.head_dim, c.depth) == (4, 12, 3)  # the messages above
    policy = enable(model, SparseConfig(core=4, anchors=2, informative_layers=2),
                    adapter=SpecAdapter(model, **change), sampler=SamplerConfig(num_steps=2))
    with pytest.raises(ValueError, match=message):
        policy.sample_dense(torch.randn(1, c.frame_tokens, c.latent_dim))


class MaskingAdapter(TwinTowerAdapter):
    """Hands the model's layers the model's own mask for the (possibly packed)
    lengths, as an adapter that copies a model's forward would;
    ``declare`` replaces the declared visibility, ``as_float`` passes the mask
    as an additive float mask."""

    def __init__(self, model, declare=False, as_float=False):
        super().__init__(model)
        self.declare, self.as_float = declare, as_float

    def layout(self):
        import dataclasses
        layout = super().layout()
        return layout if self.declare is False else dataclasses.replace(layout, visibility=self.declare)

    def layer_mask(self, n_action, n_obs, n_future, device):
        mask = self.model.joint_mask(n_action, n_obs, n_future, device)
        return torch.zeros(mask.shape).masked_fill(~mask, float("-inf")) if self.as_float else mask


def masking_policy(model, **kw):
    return enable(model, SparseConfig(core=5, anchors=3, informative_layers=2), adapter=MaskingAdapter(model, **kw),
                  sampler=SamplerConfig(num_steps=3))


def test_the_models_own_mask_is_checked_against_the_declared_visibility():
    model = TwinTowerWAM().eval()
    c = model.cfg
    obs = torch.randn(2, c.frame_tokens, c.latent_dim, generator=torch.Generator().manual_seed(3))
    plain = enable(model, SparseConfig(core=5, anchors=3, informative_layers=2), adapter=TwinTowerAdapter(model),
                   sampler=SamplerConfig(num_steps=3))
    noise = plain.engine.initial_noise(2, torch.Generator().manual_seed(4))
    # The model's mask agrees with the declared visibility, dense and packed: the same chunk as without it.
    masked = masking_policy(model)
    for run in ("sample", "sample_dense"):
        want, got = getattr(plain, run)(obs, noise=noise), getattr(masked, run)(obs, noise=noise)
        assert torch.equal(got.actions, want.actions)
    # Declared: everything sees everything; the model's mask hides the actions from the video tokens.
    with pytest.raises(ValueError, match=r"the model's attn_mask differs from the adapter's declared visibility "
                                         rf"in \d+ of \d+ query-key pairs, first at query {c.horizon}, key 0 \(the mask says "
                                         r"hidden, the layout .* says visible\)"):
        masking_policy(model, declare=None).sample(obs, noise=noise)
    with pytest.raises(ValueError, match=r"the model's attn_mask is torch.float32; only a boolean mask"):
        masking_policy(model, as_float=True).sample(obs, noise=noise)


def test_sdpa_router_passes_sdpas_default_scale_and_the_models_mask():
    seen = []

    def attention(layer, q, k, v, scale=None, **kw):
        seen.append((scale, kw.get("attn_mask")))
        return q

    class MaskedSite(torch.nn.Module):
        def forward(self, q, mask=None, scale=None):
            return F.scaled_dot_product_attention(q, q, q, attn_mask=mask, scale=scale)

    site = MaskedSite()
    router = SdpaRouter([site])
    q = torch.randn(1, 2, 5, 16)
    mask = torch.ones(5, 5, dtype=torch.bool)
    with router.route(attention):
        site(q)
        site(q, mask, scale=0.5)
    assert seen[0] == (16 ** -0.5, None)  # what SDPA itself would use, not the adapter's spec
    assert seen[1][0] == 0.5 and seen[1][1] is mask


def test_enable_refuses_a_model_that_is_not_the_adapters():
    a, b = TwinTowerWAM().eval(), TwinTowerWAM().eval()
    with pytest.raises(ValueError, match=r"model \(TwinTowerWAM\) is not the model that adapter \(TwinTowerAdapter\) "
                                         r"wraps \(TwinTowerWAM\)"):
        enable(a, SparseConfig(core=4, anchors=2, informative_layers=2), adapter=TwinTowerAdapter(b))
    enable(b, SparseConfig(core=4, anchors=2, informative_layers=2), adapter=TwinTowerAdapter(b))  # the same: fine


def test_the_twin_tower_adapter_checks_its_model_and_observation():
    with pytest.raises(TypeError, match="model must be a sparse_wam_rt.models.twin_tower.TwinTowerWAM, got Linear"):
        TwinTowerAdapter(torch.nn.Linear(2, 2))
    policy = twin(4, 2, steps=2)
    c = policy.model.cfg
    shape = rf"\(B, {c.frame_tokens}, {c.latent_dim}\)"
    for obs in (torch.randn(1, c.frame_tokens + 1, c.latent_dim), torch.randn(1, c.frame_tokens, c.latent_dim + 1),
                torch.randn(c.frame_tokens, c.latent_dim)):
        with pytest.raises(ValueError, match=rf"obs must have shape {shape}, got \({', '.join(map(str, obs.shape))},?\)"):
            policy.sample(obs)
    with pytest.raises(TypeError, match="obs must be floating, got torch.int64"):
        policy.sample(torch.zeros(1, c.frame_tokens, c.latent_dim, dtype=torch.int64))
    with pytest.raises(TypeError, match=rf"obs must be a tensor {shape}, got list"):
        policy.adapter.prepare([1.0], unconditional=False)
    # float64 observations are the model's dtype inside (its Linear layers would refuse them otherwise)
    obs, noise = data(policy, batch=1)
    want = policy.sample(obs, noise=noise).actions
    assert torch.equal(policy.sample(obs.double(), noise=noise).actions, want)


def test_the_default_batch_size_reads_tuples_lists_and_objects():
    adapter = TwinTowerAdapter(TwinTowerWAM().eval())
    t = torch.zeros(3, 2)
    assert adapter.batch_size((None, t)) == 3 and adapter.batch_size([t]) == 3 and adapter.batch_size({"x": t}) == 3

    class Conditions:
        def __init__(self):
            self.label, self.x = "a", t

    assert adapter.batch_size(Conditions()) == 3
    for bad in ((1, 2), 7, "text"):
        with pytest.raises(TypeError, match=rf"cannot infer the batch size of {type(bad).__name__}: override batch_size\(\)"):
            adapter.batch_size(bad)



def test_attention_spec_refuses_bad_geometry():
    from sparse_wam_rt.adapters import AttentionSpec

    assert AttentionSpec(2, 4, 2, 8).softmax_scale == 8 ** -0.5
    assert AttentionSpec(2, 4, 2, 8, scale=0.5).softmax_scale == 0.5
    for kw, match in [(dict(num_layers=0), "AttentionSpec.num_layers must be a positive int, got 0"),
                      (dict(head_dim=True), "AttentionSpec.head_dim must be a positive int, got True"),
                      (dict(num_kv_heads=3), "num_heads=4 must be a multiple of num_kv_heads=3"),
                      (dict(scale=-0.1), r"AttentionSpec.scale must be None or a finite float > 0, got -0.1"),
                      (dict(scale=float("nan")), r"AttentionSpec.scale must be None or a finite float > 0, got nan")]:
        with pytest.raises(ValueError, match=match):
            AttentionSpec(**{**dict(num_layers=2, num_heads=4, num_kv_heads=2, head_dim=8), **kw})


def test_the_spec_may_declare_the_models_own_kv_heads_when_it_repeats_them():
    model = TwinTowerWAM().eval()
    c = model.cfg
    assert c.kv_heads < c.heads  # the model repeats its kv heads before SDPA
    obs = torch.randn(1, c.frame_tokens, c.latent_dim)
    sampler = SamplerConfig(num_steps=2)
    config = SparseConfig(core=4, anchors=2, informative_layers=2)
    noise = enable(model, config, adapter=TwinTowerAdapter(model), sampler=sampler).engine.initial_noise(
        1, torch.Generator().manual_seed(0))
    want = enable(model, config, adapter=TwinTowerAdapter(model), sampler=sampler).sample(obs, noise=noise)
    got = enable(model, config, adapter=SpecAdapter(model, num_kv_heads=c.kv_heads), sampler=sampler).sample(
        obs, noise=noise)
    assert torch.equal(got.actions, want.actions)
    # k/v with neither the declared nor the query head count are refused
    attention = enable(model, config, adapter=TwinTowerAdapter(model), sampler=sampler).engine.dense_attention
    n = attention.layout.total
    q, kv = torch.randn(1, c.heads, n, c.head_dim), torch.randn(1, 2, n, c.head_dim)
    with pytest.raises(ValueError, match=rf"k/v have 2/2 heads \(k of dim {c.head_dim}\), the adapter's "
                                         rf"AttentionSpec says num_kv_heads = {c.heads} \(or num_heads = {c.heads}"):
        attention(0, q, kv, kv)
    with pytest.raises(ValueError, match=rf"attn_mask must broadcast to \(\.\.\., {n}, {n}\)"):
        attention(0, q, q, q, attn_mask=torch.ones(3, n, dtype=torch.bool))


def test_attention_spec_takes_any_real_scale():
    import numpy as np
    from sparse_wam_rt.adapters import AttentionSpec

    for scale in (np.float32(0.25), torch.tensor(0.25), 1):
        assert AttentionSpec(2, 4, 2, 8, scale=scale).softmax_scale == pytest.approx(float(scale))
    for bad in (True, "0.1", torch.ones(2)):
        with pytest.raises(ValueError, match="AttentionSpec.scale must be None or a finite float > 0"):
            AttentionSpec(2, 4, 2, 8, scale=bad)


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_a_reduced_precision_twin_tower_keeps_all_as_dense(dtype):
    """The engine hands forward float32 latents whatever the model's dtype
    (WAMAdapter.forward); the worked adapter casts them where they meet the
    model's, so a bf16 or fp16 model runs, and keep-all equals dense."""
    torch.manual_seed(0)
    model = TwinTowerWAM(TwinTowerConfig()).eval().to(dtype)
    ns = model.cfg.frame_tokens
    policy = enable(model, SparseConfig(core=ns - 5, anchors=5, informative_layers=2),
                    adapter=TwinTowerAdapter(model), sampler=SamplerConfig(num_steps=3))
    obs, noise = data(policy, batch=1)
    dense, sparse = policy.sample_dense(obs, noise=noise), policy.sample(obs, noise=noise)
    assert dense.actions.dtype == torch.float32 and torch.isfinite(dense.actions).all()
    assert torch.equal(sparse.actions, dense.actions)


def test_a_float64_model_runs_dense_and_is_refused_sparse_at_its_first_site():
    model = TwinTowerWAM(TwinTowerConfig()).eval().double()
    policy = enable(model, SparseConfig(core=4, anchors=2, informative_layers=2),
                    adapter=TwinTowerAdapter(model), sampler=SamplerConfig(num_steps=2))
    obs, noise = data(policy, batch=1)
    assert torch.isfinite(policy.sample_dense(obs, noise=noise).actions).all()
    with pytest.raises(TypeError, match="attention site 0: q is float64, and Pilot's scoring and packing kernels "
                                        "take float32, float16 or bfloat16"):
        policy.sample(obs, noise=noise)


class BrokenForwardAdapter(TwinTowerAdapter):
    """Returns ``shape(v_future, v_action)`` from its forward."""

    def __init__(self, model, shape):
        super().__init__(model)
        self.shape = shape

    def forward(self, *args):
        return self.shape(*super().forward(*args))


@pytest.mark.parametrize("shape, error, message", [
    (lambda f, a: (f, a, a), TypeError, r"BrokenForwardAdapter.forward must return a pair of tensors \(v_future, "
                                         r"v_action\), got a tuple of 3"),
    (lambda f, a: f, TypeError, "must return a pair of tensors .*, got Tensor"),
    (lambda f, a: (f, a.round().long()), TypeError, "BrokenForwardAdapter.forward returned v_action of dtype int64; "
                                                    "velocities must be floating point"),
    (lambda f, a: (f[:, 1:], a), ValueError, "BrokenForwardAdapter.forward returned velocities of shapes"),
])
def test_a_forward_that_breaks_the_contract_is_refused(shape, error, message):
    model = TwinTowerWAM(TwinTowerConfig()).eval()
    policy = enable(model, SparseConfig(core=4, anchors=2, informative_layers=2),
                    adapter=BrokenForwardAdapter(model, shape), sampler=SamplerConfig(num_steps=2))
    obs, noise = data(policy, batch=1)
    with pytest.raises(error, match=message):
        policy.sample_dense(obs, noise=noise)


def test_a_token_tensor_span_must_be_a_tuple_of_names():
    with pytest.raises(TypeError, match=r"TokenTensor.span must be a tuple of segment names, got the string "
                                        r"'fut'; write \('fut',\)"):
        TokenTensor(torch.zeros(1, 4, 2), "fut")
    assert TokenTensor(torch.zeros(1, 4, 2), ("fut",)).span == ("fut",)
