"""Reference WAMs: presets, structure, masks, RoPE, checkpoints, FLOP counter."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from sparse_wam_rt.adapters import JointWAMAdapter
from sparse_wam_rt.models import (JointWAM, WAMConfig, WAMInputs, build_model, chunk_flops, example_inputs,
                                  forward_flops, get_preset, prepare_flops, scaled_down)
from sparse_wam_rt.models.flops import attention_pairs, scoring_flops
from sparse_wam_rt.models.rope import apply_rope, rope_angles_1d, rope_angles_3d, rope_factors, rope_table, rotate
from sparse_wam_rt.models.wam import Modulation
from sparse_wam_rt.pilot import SparseConfig, enable
from sparse_wam_rt.pilot.attention import attention_pairs as layout_pairs

from pilot_helpers import PRESET_CASES, small_config, tiny_variant

# ALGORITHM.md section 6: layers, views, Ns, F, steps, guidance.
PAPER = {
    "cosmos3-nano": (36, 3, 360, 8, 4, 3.0),
    "cosmos3-edge": (28, 3, 340, 8, 4, 3.0),
    "fastwam-joint": (30, 2, 98, 2, 10, 1.0),
}


@pytest.mark.parametrize("name", list(PAPER))
def test_presets_have_the_paper_shapes(name):
    cfg = get_preset(name)
    layers, views, ns, frames, steps, w = PAPER[name]
    assert (cfg.num_layers, len(cfg.frame_grid), cfg.tokens_per_frame, cfg.future_frames, cfg.num_steps,
            cfg.guidance_scale) == (layers, views, ns, frames, steps, w)
    assert cfg.action_horizon == 32 and cfg.shift == 5.0
    assert cfg.action_horizon // cfg.future_frames == {"fastwam-joint": 16}.get(name, 4)  # G
    assert cfg.notes  # says what is assumed


def test_public_backbone_facts():
    fw, nano, edge = get_preset("fastwam-joint"), get_preset("cosmos3-nano"), get_preset("cosmos3-edge")
    assert fw.mixture_of_transformers and (fw.video_hidden, fw.action_hidden, fw.num_heads, fw.head_dim,
                                           fw.video_ffn) == (3072, 1024, 24, 128, 14336)
    assert fw.attention_mask == "fastwam" and fw.text_mode == "cross"
    assert (nano.video_hidden, nano.num_heads, nano.num_kv_heads, nano.head_dim) == (4096, 32, 8, 128)
    assert not nano.mixture_of_transformers and not edge.mixture_of_transformers
    with torch.device("meta"):
        sizes = {n: sum(p.numel() for p in JointWAM(get_preset(n)).parameters()) for n in PAPER}
    assert 6e9 < sizes["cosmos3-nano"] < 9e9          # an 8B-class backbone
    assert 1.2e9 < sizes["cosmos3-edge"] < 2.5e9      # 2B class
    assert 4.5e9 < sizes["fastwam-joint"] < 7e9       # Wan2.2-5B video expert + action expert


def test_unknown_preset_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown preset 'nope'.*tiny"):
        get_preset("nope")


@pytest.mark.parametrize("name", PRESET_CASES)
def test_forward_shapes_and_structure(name):
    cfg = small_config(name)
    model = build_model(cfg)
    inputs = example_inputs(cfg, 2, generator=torch.Generator().manual_seed(0))
    x_f = torch.randn(2, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels)
    x_a = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    with torch.inference_mode():
        v_f, v_a = model(inputs, x_f, x_a, torch.full((2,), 0.5))
    assert v_f.shape == x_f.shape and v_a.shape == x_a.shape
    assert torch.isfinite(v_f).all() and torch.isfinite(v_a).all()
    assert (model.blocks[0].action is not None) == cfg.mixture_of_transformers
    if cfg.mixture_of_transformers:
        assert model.blocks[0].action.qkv.in_features == cfg.action_hidden != cfg.video_hidden
    assert model.blocks[0].video.qkv.out_features == (cfg.num_heads + 2 * cfg.num_kv_heads) * cfg.head_dim


def test_the_model_refuses_grad_mode_with_a_clear_error_and_the_engine_never_needs_it():
    cfg = small_config("tiny")
    model = build_model(cfg)
    inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(0))
    x_f = torch.randn(1, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels)
    x_a = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    with pytest.raises(RuntimeError, match=r"JointWAM is an inference model .* torch.no_grad\(\)"):
        model(inputs, x_f, x_a, torch.tensor([0.5]))
    with torch.no_grad():
        want = model(inputs, x_f, x_a, torch.tensor([0.5]))
    model.requires_grad_(False)  # frozen: grad mode is fine
    got = model(inputs, x_f, x_a, torch.tensor([0.5]))
    assert all(torch.equal(g, w) for g, w in zip(got, want))
    model.requires_grad_(True)
    # The engine samples without autograd whatever the caller's grad mode.
    policy = enable(model, SparseConfig.for_preset("tiny", backend="eager"))
    noise = policy.engine.initial_noise(1, torch.Generator().manual_seed(1))
    chunk = policy.engine.run_chunk(inputs, noise)
    with torch.inference_mode():
        sampled = policy.engine.run_chunk(inputs, noise)
    assert torch.equal(chunk.actions, sampled.actions) and not chunk.actions.requires_grad


def _velocities(model, cfg, x_a, x_f=None, obs=None, seed=0):
    g = torch.Generator().manual_seed(seed)
    inputs = example_inputs(cfg, 1, generator=g)
    if obs is not None:
        inputs = WAMInputs(obs, inputs.text)
    x_f = torch.randn(1, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels, generator=g) if x_f is None else x_f
    with torch.inference_mode():
        return model(inputs, x_f, x_a, torch.tensor([0.7]))


def test_block_mask_video_tokens_see_no_action_token():
    cfg = small_config("fastwam-joint")
    model = build_model(cfg)
    a1, a2 = torch.randn(2, 1, cfg.action_horizon, cfg.action_dim)
    vf1, va1 = _velocities(model, cfg, a1)
    vf2, va2 = _velocities(model, cfg, a2)
    assert torch.equal(vf1, vf2)          # future velocity blind to actions
    assert not torch.allclose(va1, va2)   # actions see themselves


def test_full_mask_future_sees_actions():
    cfg = small_config("cosmos3-edge")
    model = build_model(cfg)
    a1, a2 = torch.randn(2, 1, cfg.action_horizon, cfg.action_dim)
    assert not torch.allclose(_velocities(model, cfg, a1)[0], _velocities(model, cfg, a2)[0])


def test_visibility_rules_match_the_paper():
    fw = get_preset("fastwam-joint").visibility()
    assert fw == {"obs": ("obs",), "future": ("obs", "future"), "action": ("obs", "future", "action")}
    edge = get_preset("cosmos3-edge").visibility()
    assert edge["text"] == ("text",) and all(set(edge[n]) == {"text", "obs", "future", "action"}
                                             for n in ("obs", "future", "action"))


def test_modulation_applies_clean_terms_to_the_leading_tokens_only():
    g = torch.Generator().manual_seed(5)
    B, n, D, n_clean = 3, 11, 8, 4
    terms = torch.randn(B, 2, 3, D, generator=g)
    h, x, y = (torch.randn(B, n, D, generator=g) for _ in range(3))
    def per_token(slot, clean):  # the per-token tensor the modulation avoids building
        noisy = (torch.arange(n) >= clean)[None, :, None]
        return torch.where(noisy, terms[:, 1, slot, None], terms[:, 0, slot, None])
    for clean in (0, n_clean, n):
        mod = Modulation(terms, clean, n)
        assert torch.allclose(mod.affine(h.clone(), 1, 0), h * per_token(1, clean) + per_token(0, clean))
        assert torch.allclose(mod.gated_add(x.clone(), y, 2), x + y * per_token(2, clean))
        with pytest.raises(ValueError, match=f"expected {n} tokens on dim 1"):
            mod.affine(h[:, 1:].clone(), 1, 0)


def test_time_terms_of_clean_tokens_do_not_depend_on_sigma():
    cfg = small_config("cosmos3-nano")
    model = build_model(cfg).eval()
    g = torch.Generator().manual_seed(3)
    inputs = example_inputs(cfg, 1, generator=g)
    ctx = model.prepare(inputs)
    x_f = torch.randn(1, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels, generator=g)
    x_a = torch.randn(1, cfg.action_horizon, cfg.action_dim, generator=g)
    seen = {}
    def attend(layer, q, k, v):  # records layer 0's keys (B, Nkv, N, d)
        seen.setdefault(len(seen), k.clone())
        return torch.nn.functional.scaled_dot_product_attention(q, k, v, enable_gqa=True)
    with torch.no_grad():
        model.forward_tokens(ctx, x_f, x_a, torch.tensor(0.3), attend=attend)
        model.forward_tokens(ctx, x_f, x_a, torch.tensor(0.8), attend=attend)
    t, ns = cfg.text_tokens, cfg.tokens_per_frame
    k03, k08 = seen[0], seen[cfg.num_layers]
    assert torch.equal(k03[:, :, :t + ns], k08[:, :, :t + ns])  # text + observation: clean
    assert not torch.allclose(k03[:, :, t + ns:], k08[:, :, t + ns:])  # future + actions: noisy


@pytest.mark.parametrize("text_mode, mot, mask", [("cross", True, "fastwam"), ("cross", False, "fastwam"),
                                                  ("prefix", True, "fastwam"), ("prefix", False, "fastwam"),
                                                  ("prefix", True, "full"), ("prefix", False, "full")])
@pytest.mark.parametrize("unconditional", [False, True])
def test_cached_clean_keys_and_values_give_the_full_forward(text_mode, mot, mask, unconditional):
    """cache_clean_kv is exact, not an approximation (float64, same weights,
    both text modes, with and without MoT, with the guidance branch's
    zero-text rows; under full attention only a text prefix is cached):
    prepare holds the cached segments' keys and values of every layer, each
    in an allocation of its own, and the rotary rows of the other tokens; a
    step's attention runs the other tokens' queries only."""
    cfg = tiny_variant(text_mode, mot, mask)
    full = build_model(cfg, seed=4, dtype=torch.float64)
    cached = build_model(cfg.replace(cache_clean_kv=True), seed=4, dtype=torch.float64)
    g = torch.Generator().manual_seed(7)
    inputs = example_inputs(cfg, 2, generator=g)
    rows = 4 if unconditional else 2
    x_f = torch.randn(rows, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels, generator=g)
    x_a = torch.randn(rows, cfg.action_horizon, cfg.action_dim, generator=g)
    sigma = torch.rand(rows, generator=g)
    queries = []

    def attend(layer, q, k, v):
        queries.append((q.shape[2], k.shape[2]))
        return own(layer, q, k, v)
    with torch.inference_mode():
        want = full.forward_tokens(full.prepare(inputs, unconditional=unconditional), x_f, x_a, sigma)
        ctx = cached.prepare(inputs, unconditional=unconditional)
        own = cached._own_attention(x_f.shape[1], x_f.device, cached=True)
        got = cached.forward_tokens(ctx, x_f, x_a, sigma, attend=attend)
    for a, b in zip(got, want):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)
    segments = {"fastwam": ("text", "obs") if text_mode == "prefix" else ("obs",), "full": ("text",)}[mask]
    assert cached.config.cached_segments == segments
    n_clean = sum(n for name, n in cfg.segments() if name in segments)
    n_step = cfg.prefix_tokens + cfg.tokens_per_frame * (1 + cfg.future_frames) + cfg.action_horizon - n_clean
    assert len(ctx.clean_kv) == cfg.num_layers and ctx.text_prefix is None
    assert (ctx.observation is None) == ("obs" in segments)
    for kv in ctx.clean_kv:
        for t in kv:  # not views of the fused QKV output, which would stay alive with them
            assert t.shape == (rows, n_clean, cfg.num_kv_heads, cfg.head_dim)
            assert t.is_contiguous() and t.untyped_storage().nbytes() == t.numel() * t.element_size()
    assert ctx.rope.shape[1] == n_step and queries == [(n_step, n_clean + n_step)] * cfg.num_layers
    # and the clean tokens' keys are not a constant: they depend on the observation
    with torch.inference_mode():
        other = cached.prepare(example_inputs(cfg, 2, generator=g), unconditional=unconditional)
    assert not torch.allclose(other.clean_kv[-1][0], ctx.clean_kv[-1][0])
    with pytest.raises(RuntimeError, match="JointWAM is an inference model"):
        cached.prepare(inputs)  # the clean tokens' forward updates activations in place


def test_rope_is_relative_and_norm_preserving():
    d = 16
    q, k = torch.randn(2, 1, 1, 1, d)  # (B, N, heads, d) each
    def rotated(x, pos):
        return apply_rope(x, rope_table(rope_angles_1d(torch.tensor([float(pos)]), d))[None])
    dots = [(rotated(q, p + 3) * rotated(k, p)).sum() for p in (0, 5, 11)]
    assert torch.allclose(torch.stack(dots), dots[0].expand(3), atol=1e-5)
    assert torch.allclose(rotated(q, 7).norm(), q.norm(), atol=1e-5)


def test_rope_table_shapes_are_checked():
    d, N = 8, 5
    table = rope_table(rope_angles_1d(torch.arange(N), d))[None]  # (1, N, 2, d)
    x = torch.randn(2, N, 3, d)
    assert torch.equal(rotate(x, *rope_factors(table)), apply_rope(x, table))
    with pytest.raises(ValueError, match=r"rope_factors: table must be \(1 or B, N, 2, d\)"):
        rope_factors(table[:, :, 0])
    with pytest.raises(ValueError, match=r"rotate: rope factors must be .* = \(\., 4, 1, 8\)"):
        rotate(x[:, :4], *rope_factors(table))


def test_seeded_weights_and_checkpoint_round_trip():
    cfg = small_config("tiny")
    a, b, c = build_model(cfg, seed=0), build_model(cfg, seed=0), build_model(cfg, seed=1)
    assert all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert not torch.equal(a.patch_embed.weight, c.patch_embed.weight)
    c.load_state_dict(a.state_dict())
    x_a = torch.randn(1, cfg.action_horizon, cfg.action_dim)
    assert all(torch.equal(u, v) for u, v in zip(_velocities(a, cfg, x_a), _velocities(c, cfg, x_a)))


def test_invalid_model_configs_raise_clear_errors():
    base = get_preset("tiny")
    with pytest.raises(ValueError, match="action_hidden .* must equal video_hidden"):
        base.replace(mixture_of_transformers=False)
    with pytest.raises(ValueError, match="num_heads=4 must be a multiple of num_kv_heads=3"):
        base.replace(num_kv_heads=3)
    with pytest.raises(ValueError, match="guidance_scale=2.0 needs text"):
        base.replace(text_mode="none", text_tokens=0, text_dim=0)
    with pytest.raises(ValueError, match="cache_clean_kv=True needs a clean segment that sees only clean ones"):
        base.replace(attention_mask="full", cache_clean_kv=True)  # cross text: nothing is step-invariant
    assert get_preset("cosmos3-edge").replace(cache_clean_kv=True).cached_segments == ("text",)
    with pytest.raises(ValueError, match="cache_clean_kv must be a bool"):
        base.replace(cache_clean_kv="yes")
    model = build_model(base)
    with pytest.raises(ValueError, match=r"observation must have shape \(B, Ns, C\) = \(B, 96, 16\)"):
        model.prepare(WAMInputs(torch.zeros(1, 95, 16), torch.zeros(1, 8, 32)))
    with pytest.raises(TypeError, match="WAMInputs.observation must be a floating-point tensor, got int64"):
        model.prepare(WAMInputs(torch.randint(0, 3, (1, 96, 16)), torch.randn(1, 8, 32)))
    with pytest.raises(TypeError, match="WAMInputs.text must be a floating-point tensor, got bool"):
        model.prepare(WAMInputs(torch.randn(1, 96, 16), torch.ones(1, 8, 32, dtype=torch.bool)))



@pytest.mark.parametrize("field,value,match", [
    ("mixture_of_transformers", "no", "mixture_of_transformers must be a bool"),
    ("text_tokens", 8.5, "text_tokens must be a non-negative int, got 8.5"),
    ("text_tokens", True, "text_tokens must be a non-negative int, got True"),
    ("text_dim", 32.5, "text_dim must be a non-negative int"),
    ("frame_grid", ((6.9, 8),), r"frame_grid must be \(\(rows, cols\), ...\) with positive int sizes"),
    ("frame_grid", (6, 8), "frame_grid must be"),
    ("frame_grid", ((6, 8, 2),), "frame_grid must be"),
    ("frame_grid", (), "frame_grid must be"),
    ("rope_theta", 0.0, "rope_theta must be a finite number > 0, got 0.0"),
    ("rope_theta", -1.0, "rope_theta must be a finite number > 0"),
    ("guidance_scale", "x", "guidance_scale must be a finite number, got 'x'"),
    ("guidance_scale", float("nan"), "guidance_scale must be a finite number"),
    ("shift", float("inf"), "shift must be a finite number > 0"),
])
def test_config_fields_of_the_wrong_kind_are_refused(field, value, match):
    with pytest.raises(ValueError, match=match):
        get_preset("tiny").replace(**{field: value})


def test_model_helpers_check_their_arguments():
    with pytest.raises(TypeError, match="a preset name or a WAMConfig, got int"):
        build_model(123)
    with pytest.raises(TypeError, match="a preset name must be a str, got list"):
        get_preset(["tiny"])
    with pytest.raises(TypeError, match="seed must be an int, got float 1.7"):
        build_model("tiny", seed=1.7)
    with pytest.raises(ValueError, match="grid_factor must be >= 1, got 0"):
        scaled_down("tiny", grid_factor=0)
    with pytest.raises(ValueError, match="batch must be >= 0, got -1"):
        example_inputs(get_preset("tiny"), -1)
    by_name = example_inputs("tiny", 2, generator=torch.Generator().manual_seed(0))
    by_config = example_inputs(get_preset("tiny"), 2, generator=torch.Generator().manual_seed(0))
    assert torch.equal(by_name.observation, by_config.observation) and torch.equal(by_name.text, by_config.text)


def test_step_inputs_of_the_wrong_shape_are_named():
    model = build_model("tiny")
    cfg = model.config
    n, C, H, A = cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels, cfg.action_horizon, cfg.action_dim
    inputs = example_inputs(cfg, 2)
    cases = [
        ((torch.randn(1, n, C), torch.randn(1, H, A), 0.5), r"x_future must be \(2, F\*Ns', 16\)"),
        ((torch.randn(2, n - 1, C), torch.randn(2, H, A), 0.5), "Ns' >= 1 tokens a frame, got \\(2, 191, 16\\)"),
        ((torch.randn(2, n, C + 1), torch.randn(2, H, A), 0.5), "x_future must be"),
        ((torch.randn(2, n, C), torch.randn(2, H + 1, A), 0.5), r"x_action must be \(2, 16, 4\), got \(2, 17, 4\)"),
        ((torch.randn(2, n, C), torch.randn(2, H, A), torch.rand(3)), r"sigma must be a scalar or \(2,\)"),
    ]
    with torch.no_grad():
        for args, match in cases:
            with pytest.raises(ValueError, match=match):
                model(inputs, *args)
        v_future, v_action = model(inputs, torch.randn(2, n, C), torch.randn(2, H, A), torch.rand(2))
    assert v_future.shape == (2, n, C) and v_action.shape == (2, H, A)


def test_rope_keeps_the_input_dtype_and_checks_shapes():
    x = torch.randn(1, 4, 2, 6, dtype=torch.bfloat16)
    table = rope_table(rope_angles_1d(torch.arange(4), 6))[None]  # float32
    out = apply_rope(x, table)
    assert out.dtype == torch.bfloat16
    torch.testing.assert_close(out, apply_rope(x.float(), table).to(torch.bfloat16), rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"positions must be \(N,\)"):
        rope_angles_1d(torch.arange(4)[:, None], 12)
    with pytest.raises(ValueError, match=r"positions must be \(N, 3\)"):
        rope_angles_3d(torch.zeros(5, 2), 12)
    with pytest.raises(ValueError, match="head_dim must be an even int >= 6, got 7"):
        rope_angles_3d(torch.zeros(5, 3), 7)


# -- FLOP counter ----------------------------------------------------------------

@pytest.mark.parametrize("name", ["tiny", "fastwam-joint", "cosmos3-edge"])
def test_flop_counter_matches_torch_counting_of_every_matmul(name):
    """torch's counter sees every linear layer (its CPU SDPA count is 0), so
    analytic total minus attention cores must equal it exactly (prepare's
    too: with cache_clean_kv it runs the clean tokens through the layers)."""
    cfg = small_config(name)
    model = build_model(cfg)
    inputs = example_inputs(cfg, 2, generator=torch.Generator().manual_seed(0))
    x_f = torch.randn(2, cfg.future_frames * cfg.tokens_per_frame, cfg.latent_channels)
    x_a = torch.randn(2, cfg.action_horizon, cfg.action_dim)
    with FlopCounterMode(display=False) as counter, torch.inference_mode():
        model(inputs, x_f, x_a, torch.full((2,), 0.5))
    fwd, prep = forward_flops(cfg, batch=2), prepare_flops(cfg, batch=2)
    cores = sum(c.parts.get(part, 0) for c in (fwd, prep) for part in ("attention", "cross_attention"))
    assert counter.get_total_flops() == fwd.total + prep.total - cores


@pytest.mark.parametrize("name", PRESET_CASES)
def test_attention_counts_only_visible_pairs(name):
    cfg = small_config(name)
    layout = JointWAMAdapter(build_model(cfg)).layout()
    assert attention_pairs(cfg) == int(layout.visibility_mask().sum()) == layout_pairs(layout)
    packed = layout.with_tokens_per_frame(3)
    assert attention_pairs(cfg, 3) == int(packed.visibility_mask().sum())
    assert forward_flops(cfg).parts["attention"] == 4 * cfg.num_layers * attention_pairs(cfg) * cfg.num_heads * cfg.head_dim


@pytest.mark.parametrize("kwargs,error,match", [
    (dict(kept_per_frame=24, full_steps=(0, 1, 2, 3, -1)), ValueError,
     "full_steps must be non-negative ints including step 0"),
    (dict(kept_per_frame=24, full_steps=(1,)), ValueError, "including step 0"),
    (dict(kept_per_frame=24, full_steps=(0.5,)), ValueError, "full_steps must be"),
    (dict(kept_per_frame=24, full_steps=0), ValueError, "full_steps must be a sequence"),
    (dict(kept_per_frame=0), ValueError, "kept_per_frame must be >= 1, got 0"),
    (dict(kept_per_frame=97), ValueError, "kept_per_frame must be <= Ns = 96, got 97"),
    (dict(batch=-1), ValueError, "batch must be >= 0, got -1"),
    (dict(num_steps=2.5), TypeError, "num_steps must be an int, got float 2.5"),
    (dict(guidance_scale="x"), ValueError, "guidance_scale must be a finite number"),
])
def test_chunk_flops_refuse_what_no_chunk_runs(kwargs, error, match):
    with pytest.raises(error, match=match):
        chunk_flops(get_preset("tiny"), **kwargs)


def test_flop_helpers_check_their_counts():
    cfg = get_preset("tiny")
    with pytest.raises(ValueError, match="tokens_per_frame must be >= 1, got -10"):
        forward_flops(cfg, tokens_per_frame=-10)
    with pytest.raises(TypeError, match="batch must be an int, got float 1.5"):
        forward_flops(cfg, batch=1.5)
    with pytest.raises(TypeError, match="factor must be an int, got float 0.5"):
        forward_flops(cfg).scaled(0.5)
    with pytest.raises(ValueError, match="guidance_scale=3.0 needs text conditioning"):
        chunk_flops(cfg.replace(text_mode="none", text_tokens=0, text_dim=0, guidance_scale=1.0), guidance_scale=3.0)
    for queries in (("bogus",), "obs"):
        with pytest.raises(ValueError, match="queries must be a tuple of segment names"):
            attention_pairs(cfg, queries=queries)
    # Full steps past the last step are ignored, as the engine's schedule ignores them.
    assert chunk_flops(cfg, kept_per_frame=24, full_steps=(0, 99)) == chunk_flops(cfg, kept_per_frame=24)


def test_chunk_flops_dense_and_sparse():
    cfg = get_preset("cosmos3-edge")
    dense = chunk_flops(cfg)
    rows = 2  # guidance 3: two branches
    assert dense["total"] == prepare_flops(cfg, batch=rows).total + 4 * forward_flops(cfg, batch=rows).total
    keep_all = chunk_flops(cfg, kept_per_frame=cfg.tokens_per_frame)
    assert keep_all["total"] == dense["total"] + scoring_flops(cfg)
    paper = chunk_flops(cfg, kept_per_frame=184)
    assert 0.4 < paper["total"] / dense["total"] < 0.75
    refresh = chunk_flops(cfg, kept_per_frame=184, full_steps=(0, 2))
    assert paper["total"] < refresh["total"] < dense["total"]


def test_compact_moves_weights_into_one_aligned_allocation_per_dtype():
    from sparse_wam_rt.models.presets import _compact

    model = build_model("tiny", seed=3, dtype=torch.bfloat16)
    model.register_buffer("steps", torch.arange(5))  # a second dtype
    before = {n: t.clone() for n, t in [*model.named_parameters(), *model.named_buffers()]}
    _compact(model, align=256)
    tensors = dict([*model.named_parameters(), *model.named_buffers()])
    assert tensors.keys() == before.keys()
    for n, t in tensors.items():
        assert t.dtype == before[n].dtype and t.shape == before[n].shape and torch.equal(t, before[n]), n
        assert (t.data_ptr() - t.untyped_storage().data_ptr()) % 256 == 0, n  # CUDA bases are 512-aligned
    storages = {t.dtype: set() for t in tensors.values()}
    for t in tensors.values():
        storages[t.dtype].add(t.untyped_storage().data_ptr())
    assert {d: len(s) for d, s in storages.items()} == {torch.bfloat16: 1, torch.int64: 1}
    assert isinstance(model.blocks[0].experts()[0].qkv.weight, torch.nn.Parameter)


def _matmul_attention(q, k, v, attn_mask=None, dropout_p=0.0, is_causal=False, scale=None, enable_gqa=False):
    """SDPA written as matmuls, which FlopCounterMode counts (its CPU SDPA counts 0)."""
    if k.shape[1] != q.shape[1]:
        k, v = (t.repeat_interleave(q.shape[1] // k.shape[1], 1) for t in (k, v))
    a = q @ k.transpose(-1, -2) * (q.shape[-1] ** -0.5 if scale is None else scale)
    if attn_mask is not None:
        a = a.masked_fill(~attn_mask, float("-inf"))
    return a.softmax(-1) @ v


@pytest.mark.parametrize("name, batch, full_steps, changes", [
    ("tiny", 1, (0,), {}), ("tiny", 2, (0, 2), {}), ("cosmos3-edge", 1, (0,), {}), ("fastwam-joint", 1, (0,), {}),
    # two key-only segments, attended per segment in prepare, and guidance rows
    ("tiny", 1, (0,), {"text_mode": "prefix", "cache_clean_kv": True}),
    ("cosmos3-edge", 1, (0,), {"cache_clean_kv": True})])  # full attention: the text prefix cached
def test_chunk_flops_count_what_a_whole_chunk_runs(monkeypatch, name, batch, full_steps, changes):
    """chunk_flops against torch's counter over whole dense and sparse chunks
    through the engine (every matmul: attention over the visible pairs,
    projections, FFN, heads, text K/V once a chunk, guidance rows, scoring).
    The CPU's separate LSE pass is left out, as on a GPU the flash kernel
    returns it; the scoring op, a C++ kernel the counter cannot see, is
    credited with its own frame's dot products."""
    import torch.nn.functional as F
    from sparse_wam_rt import ops
    from sparse_wam_rt.models import scaled_down
    from sparse_wam_rt.pilot import SamplerConfig, profiling

    cfg = (get_preset(name) if name == "tiny" else scaled_down(name)).replace(**changes)
    monkeypatch.setattr(F, "scaled_dot_product_attention", _matmul_attention)
    extra = {"lse": 0, "scores": 0}
    lse_pass, score_op = profiling.action_logsumexp, ops.action_future_scores

    def counted_lse(q_act, keys, scale):
        extra["lse"] += 2 * q_act.shape[0] * q_act.shape[1] * q_act.shape[2] * keys.shape[2] * q_act.shape[3]
        return lse_pass(q_act, keys, scale)

    def counted_scores(q_act, k_fut, lse, alpha, **kw):
        B, Nh, H, d = q_act.shape
        extra["scores"] += 2 * B * Nh * H * (k_fut.shape[2] // alpha.shape[0]) * d
        return score_op(q_act, k_fut, lse, alpha, **kw)

    monkeypatch.setattr(profiling, "action_logsumexp", counted_lse)
    monkeypatch.setattr(ops, "action_future_scores", counted_scores)
    ns = cfg.tokens_per_frame
    core, anchors = max(1, ns // 4), max(1, ns // 6)
    policy = enable(build_model(cfg), SparseConfig(core=core, anchors=anchors, informative_layers=2,
                                                   full_steps=full_steps, backend="eager"),
                    sampler=SamplerConfig(num_steps=cfg.num_steps, shift=cfg.shift, guidance_scale=cfg.guidance_scale))
    g = torch.Generator().manual_seed(1)
    inputs, noise = example_inputs(cfg, batch, generator=g), policy.engine.initial_noise(batch, g)
    counted = {}
    for sparse in (False, True):
        extra.update(lse=0, scores=0)
        with FlopCounterMode(display=False) as counter, torch.inference_mode():
            policy.sample(inputs, noise=noise, sparse=sparse)
        counted[sparse] = counter.get_total_flops() - extra["lse"] + extra["scores"]
    assert counted[False] == chunk_flops(cfg, batch=batch)["total"]
    assert counted[True] == chunk_flops(cfg, kept_per_frame=core + anchors, full_steps=full_steps, batch=batch)["total"]
