"""Builders shared by the engine, model, adapter and demo tests (CPU-sized)."""

import torch

from sparse_wam_rt.models import build_model, example_inputs, get_preset, scaled_down
from sparse_wam_rt.pilot import SamplerConfig, SparseConfig, enable

#: Every preset structure that fits the CPU: tiny as is, the paper presets scaled down.
PRESET_CASES = ("tiny", "fastwam-joint", "cosmos3-edge", "cosmos3-nano")


def small_config(name):
    return get_preset(name) if name == "tiny" else scaled_down(name)


def tiny_variant(text_mode, mot, mask, **changes):
    """tiny with another text mode, expert split (MoT or one shared expert) and mask."""
    base = get_preset("tiny")
    return base.replace(text_mode=text_mode, mixture_of_transformers=mot, attention_mask=mask,
                        action_hidden=base.action_hidden if mot else base.video_hidden, **changes)


def make_policy(name="tiny", *, core=None, anchors=None, full_steps=(0,), num_steps=None, seed=0, model=None,
                **sparse):
    """A policy over a seeded CPU model (``model``: WAMConfig fields to
    replace); budgets default to a third of Ns."""
    cfg = small_config(name).replace(**(model or {}))
    ns = cfg.tokens_per_frame
    core = max(1, ns // 4) if core is None else core
    anchors = max(1, ns // 8) if anchors is None else anchors
    sparse.setdefault("informative_layers", 2)
    config = SparseConfig(core=core, anchors=anchors, full_steps=full_steps, **sparse)
    sampler = SamplerConfig(num_steps=num_steps or cfg.num_steps, shift=cfg.shift, guidance_scale=cfg.guidance_scale)
    return enable(build_model(cfg, seed=seed), config, sampler=sampler)


def keep_all(name, **kw):
    """A policy whose budgets keep every token (core + anchors = Ns)."""
    ns = small_config(name).tokens_per_frame
    return make_policy(name, core=ns - ns // 3, anchors=ns // 3, **kw)


def inputs_and_noise(policy, batch=2, seed=0):
    g = torch.Generator().manual_seed(1000 + seed)
    cfg = policy.adapter.config
    return example_inputs(cfg, batch, generator=g), policy.engine.initial_noise(batch, g)


def rel_err(a, b):
    return float((a.double() - b.double()).norm() / b.double().norm())


def take_the_graphs_path_on_the_cpu(monkeypatch):
    """The engine then takes its graphs-backend path on the CPU: its runners
    are "graphs" runners, whose StaticSteps run without capture (the same
    static buffers and checks, the function run on them), and an adapter
    with ``capturable_prepare`` gets its context from the context runner."""
    from sparse_wam_rt.pilot.engine import PilotEngine

    monkeypatch.setattr(PilotEngine, "backend", property(lambda self: "graphs"))
