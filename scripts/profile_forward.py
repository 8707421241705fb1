#!/usr/bin/env python
"""Where one denoiser step of a preset spends its GPU time, dense or sparse.

    python scripts/profile_forward.py --preset cosmos3-edge [--step dense|full|sparse] [--top 25]

Builds the preset in bf16 on CUDA and runs one engine step eagerly over every
branch (2 rows with classifier-free guidance): the dense step, Pilot's full
step (the dense forward with every layer scored, ``--step full``), or the
sparse step of the selection a profiled chunk makes (``--step sparse``). Prints the
step's median wall time, torch.profiler's table of CUDA kernels by total
time, and the kernel time by kind (GEMMs, attention, sparse_wam_rt's own
kernels, the rest) against the wall time: what is left is host time and
launch gaps. Diagnostics for the model's efficiency, not a benchmark of record.
"""

from __future__ import annotations

import argparse
import re
import sys

import torch
from torch.profiler import ProfilerActivity, profile

from sparse_wam_rt.models import build_model, example_inputs, get_preset
from sparse_wam_rt.pilot import SparseConfig, enable
from sparse_wam_rt.pilot.engine import DenseStep, ProfiledStep
from sparse_wam_rt.timing import median_ms

#: Kernel kinds by name, first match wins.
KINDS = (
    ("gemm", re.compile(r"gemm|nvjet|xmma|cutlass|cublas", re.I)),
    ("attention", re.compile(r"flash|fmha|attention|sdpa|efficient", re.I)),
    ("sparse_wam_rt", re.compile(r"sparse_wam_rt")),
)


def kernel_kind(name: str) -> str:
    """The kind of a CUDA kernel by its name (KINDS), else "other"."""
    return next((kind for kind, pattern in KINDS if pattern.search(name)), "other")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cosmos3-edge")
    p.add_argument("--step", choices=("dense", "full", "sparse"), default="dense")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("profile_forward: needs a CUDA device", file=sys.stderr)
        return 2
    device = torch.device("cuda")
    cfg = get_preset(args.preset)
    model = build_model(cfg, seed=0, device=device, dtype=torch.bfloat16).eval()
    inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(1), device=device)
    policy = enable(model, SparseConfig.for_preset(args.preset).replace(backend="eager"))
    engine = policy.engine
    x_f, x_a = engine.initial_noise(1, torch.Generator().manual_seed(2))
    with torch.inference_mode():
        ctx = engine.adapter.prepare(inputs, unconditional=engine.sampler.branches == 2)
        sigma = engine.sigmas(device)[1]
        if args.step == "dense":
            step = DenseStep(engine.adapter, ctx, engine.dense_attention, engine.sampler)
            call = lambda: step(x_f, x_a, sigma)  # noqa: E731
            what = f"dense step ({ctx.batch} rows)"
        elif args.step == "full":
            step = ProfiledStep(engine.adapter, ctx, engine.dense_attention, engine.sampler,
                                engine.spec.num_layers, x_f.shape[0])
            full_inputs = step.inputs(x_f, x_a, sigma, engine.alpha(device))
            call = lambda: step.fn(*full_inputs)  # noqa: E731
            what = f"full step, {engine.spec.num_layers} layers scored ({ctx.batch} rows)"
        else:
            selection = engine.run_chunk(inputs, (x_f, x_a), mode="sparse").selection
            step = engine.build_sparse_step(ctx, selection)
            cached = torch.zeros_like(x_f, dtype=torch.float32)
            call = lambda: step(x_f, x_a, sigma, cached)  # noqa: E731
            what = f"sparse step ({ctx.batch} rows, {selection.shape[-1]} of {cfg.tokens_per_frame} tokens per frame)"
        ms, _ = median_ms(call, device, warmup=3, runs=10)
        print(f"{args.preset}: {what} median {ms:.2f} ms")
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            call()
            torch.cuda.synchronize()
    events = prof.key_averages()
    print(events.table(sort_by="cuda_time_total", row_limit=args.top, max_name_column_width=70))
    by_kind: dict[str, float] = {}
    for ev in events:
        if "CUDA" not in str(ev.device_type):
            continue
        us = getattr(ev, "self_device_time_total", None)
        us = getattr(ev, "self_cuda_time_total", 0.0) if us is None else us
        kind = kernel_kind(ev.key)
        by_kind[kind] = by_kind.get(kind, 0.0) + us
    busy = sum(by_kind.values()) / 1e3
    print(f"kernel time {busy:.2f} ms of a {ms:.2f} ms step ({100 * busy / ms:.0f} % busy; "
          f"the rest is host time and launch gaps)")
    for kind, us in sorted(by_kind.items(), key=lambda kv: -kv[1]):
        print(f"  {kind:14s} {us / 1e3:8.2f} ms  {100 * us / 1e3 / busy:5.1f} % of kernel time")
    return 0


if __name__ == "__main__":
    sys.exit(main())
