#!/usr/bin/env python
"""Where one dense denoiser forward of a preset spends its GPU time.

    python scripts/profile_forward.py --preset cosmos3-edge [--rows 2] [--top 25]

Builds the preset in bf16 on CUDA, runs the engine's dense step (every branch:
``--rows`` rows, 2 with classifier-free guidance), and prints torch.profiler's
table of CUDA kernels by total time, plus the forward's median wall time.
Diagnostics for the model's efficiency, not a benchmark of record.
"""

from __future__ import annotations

import argparse

import torch
from torch.profiler import ProfilerActivity, profile

from sparse_wam_rt.models import build_model, example_inputs, get_preset
from sparse_wam_rt.pilot import SparseConfig, enable
from sparse_wam_rt.pilot.engine import DenseStep
from sparse_wam_rt.timing import median_ms


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cosmos3-edge")
    p.add_argument("--top", type=int, default=25)
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        raise SystemExit("profile_forward.py needs a CUDA device")
    device = torch.device("cuda")
    cfg = get_preset(args.preset)
    model = build_model(cfg, seed=0, device=device, dtype=torch.bfloat16).eval()
    inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(1), device=device)
    policy = enable(model, SparseConfig.for_preset(args.preset).replace(backend="eager"))
    engine = policy.engine
    x_f, x_a = engine.initial_noise(1, torch.Generator().manual_seed(2))
    with torch.inference_mode():
        ctx = engine.adapter.prepare(inputs, unconditional=engine.sampler.branches == 2)
        step = DenseStep(engine.adapter, ctx, engine.dense_attention, engine.sampler)
        sigma = engine.sigmas(device)[1]
        ms, _ = median_ms(lambda: step(x_f, x_a, sigma), device, warmup=3, runs=10)
        print(f"{args.preset}: dense step ({ctx.batch} rows) median {ms:.2f} ms")
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            step(x_f, x_a, sigma)
            torch.cuda.synchronize()
    print(prof.key_averages().table(sort_by="cuda_time_total", row_limit=args.top, max_name_column_width=70))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
