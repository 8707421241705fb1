#!/usr/bin/env python
"""Where select_tokens or action_future_scores spends its GPU time, kernel by kernel.

    python scripts/profile_kernels.py [--op selection|scoring] [--shapes edge,nano,fastwam] [--calls 50]
    SPARSE_WAM_RT_PDL=0 python scripts/profile_kernels.py     # each selection kernel's own time
    ncu ... python scripts/profile_kernels.py --once          # one call per shape, for Nsight Compute

For each paper shape (bench/kernels.py's PRESETS; for scoring also "large",
its F*Ns = 32768 roofline shape), prints torch.profiler's average device
time of every kernel of one call, and the median time of one call between
CUDA events over back-to-back calls (warm L2), on the host alone (launch
cost) and replayed as one CUDA graph (device time without the host). Inputs:
selection gets attention-mass-like random scores, scoring bench/kernels.py's
bf16 contiguous q/k/lse/alpha. With programmatic dependent launch on (the
default), a selection kernel's span includes its wait for the previous
kernel; SPARSE_WAM_RT_PDL=0 makes the spans each kernel's own. Diagnostics,
not a benchmark of record (that is bench/kernels.py).
(Named profile_selection.py, selection only, until the forty-fourth session.)
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "bench"))
from kernels import LARGE, PRESETS, scoring_inputs, selection_scores  # noqa: E402

import sparse_wam_rt as swr  # noqa: E402
from sparse_wam_rt.timing import median_ms  # noqa: E402


OPS = ("selection", "scoring")


def shapes_of(op: str) -> dict:
    """The shapes --shapes may name for ``op``."""
    return dict(PRESETS, large=LARGE) if op == "scoring" else dict(PRESETS)


def op_call(op: str, c: dict):
    """(a no-argument call of ``op`` at shape ``c`` on CUDA, the shape in words)."""
    if op == "scoring":
        q, k, lse, alpha = scoring_inputs(c, "cuda")
        shape = f"B {c['B']} Nh {c['Nh']} Nkv {c['Nkv']} d {c['d']} F {c['F']} Ns {c['Ns']} H {c['H']} bf16"
        return (lambda: swr.action_future_scores(q, k, lse, alpha)), shape
    scores = selection_scores(c, "cuda")
    shape = f"B {c['B']} L {c['L']} F {c['F']} Ns {c['Ns']} Kc {c['Kc']} Ks {c['Ks']}"
    return (lambda: swr.select_tokens(scores, core=c["Kc"], anchors=c["Ks"])), shape


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--op", choices=OPS, default="selection", help="which op to profile (default selection)")
    p.add_argument("--shapes", default="edge,nano,fastwam",
                   help="comma-separated bench/kernels.py PRESETS names (and \"large\" for scoring)")
    p.add_argument("--calls", type=int, default=50, help="calls per profile and per timing")
    p.add_argument("--once", action="store_true", help="one warm-up and one call per shape (for ncu)")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("profile_kernels: needs a CUDA device", file=sys.stderr)
        return 2
    names = [n for n in args.shapes.split(",") if n]
    known = shapes_of(args.op)
    unknown = [n for n in names if n not in known]
    if unknown:
        p.error(f"--shapes: unknown {unknown} for --op {args.op}; known: {sorted(known)}")
    print(f"profile_kernels: {args.op}, {torch.cuda.get_device_name()}, "
          f"SPARSE_WAM_RT_PDL={os.environ.get('SPARSE_WAM_RT_PDL', '(unset: on)')}")
    for name in names:
        call, shape = op_call(args.op, known[name])
        call()
        torch.cuda.synchronize()
        if args.once:
            call()
            torch.cuda.synchronize()
            print(f"{name}: {shape}: one call")
            continue
        from torch.profiler import ProfilerActivity, profile

        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            for _ in range(args.calls):
                call()
            torch.cuda.synchronize()
        print(f"\n{name}: {shape}")
        total = 0.0
        for ev in prof.key_averages():
            if "CUDA" not in str(ev.device_type) or ev.count < args.calls:
                continue
            us = getattr(ev, "device_time", None) or getattr(ev, "cuda_time", 0.0)
            total += us * ev.count / args.calls
            print(f"  {us:8.2f} us  x{ev.count // args.calls}  {ev.key[:100]}")
        print(f"  {total:8.2f} us  sum of the spans per call")
        def calls():
            for _ in range(args.calls):
                call()

        def us_per_call(fn) -> float:  # median of 5 event-timed runs of fn, per call
            return 1e3 * median_ms(fn, "cuda", warmup=0, runs=5)[0] / args.calls

        print(f"  {us_per_call(calls):8.2f} us  per call, back to back (median of 5 x {args.calls})")
        # The host's share: launching alone, without waiting for the device.
        torch.cuda.synchronize()
        t0 = time.perf_counter()
        calls()
        host_us = 1e6 * (time.perf_counter() - t0) / args.calls
        torch.cuda.synchronize()
        print(f"  {host_us:8.2f} us  per call on the host (launch only)")
        # Device time alone: the calls recorded once as a CUDA graph and replayed.
        graph = torch.cuda.CUDAGraph()
        side = torch.cuda.Stream()
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            call()  # warm-up on the capture stream
            with torch.cuda.graph(graph, stream=side):
                calls()
        torch.cuda.current_stream().wait_stream(side)
        graph.replay()
        print(f"  {us_per_call(graph.replay):8.2f} us  per call, graph replay (median of 5 x {args.calls})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
