#!/usr/bin/env python
"""Where select_tokens spends its GPU time, kernel by kernel.

    python scripts/profile_selection.py [--shapes edge,nano,fastwam] [--calls 50]
    SPARSE_WAM_RT_PDL=0 python scripts/profile_selection.py     # each kernel's own time
    ncu ... python scripts/profile_selection.py --once          # one call per shape, for Nsight Compute

For each paper shape (bench/kernels.py's PRESETS, attention-mass-like random
scores), prints torch.profiler's average device time of every kernel of one
select_tokens call, and the median time of one call between CUDA events over
back-to-back calls, on the host alone (launch cost) and replayed as one
CUDA graph (device time without the host). With programmatic dependent launch on (the default), a
kernel's span includes its wait for the previous kernel; SPARSE_WAM_RT_PDL=0
makes the spans each kernel's own. Diagnostics, not a benchmark of record.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import torch

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "bench"))
from kernels import PRESETS, selection_scores  # noqa: E402

import sparse_wam_rt as swr  # noqa: E402
from sparse_wam_rt.timing import median_ms  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--shapes", default="edge,nano,fastwam", help="comma-separated PRESETS names")
    p.add_argument("--calls", type=int, default=50, help="calls per profile and per timing")
    p.add_argument("--once", action="store_true", help="one warm-up and one call per shape (for ncu)")
    args = p.parse_args(argv)
    if not torch.cuda.is_available():
        print("profile_selection: needs a CUDA device", file=sys.stderr)
        return 2
    names = [n for n in args.shapes.split(",") if n]
    unknown = [n for n in names if n not in PRESETS]
    if unknown:
        p.error(f"--shapes: unknown {unknown}; known: {sorted(PRESETS)}")
    print(f"profile_selection: {torch.cuda.get_device_name()}, "
          f"SPARSE_WAM_RT_PDL={os.environ.get('SPARSE_WAM_RT_PDL', '(unset: on)')}")
    for name in names:
        c = PRESETS[name]
        scores = selection_scores(c, "cuda")
        call = lambda: swr.select_tokens(scores, core=c["Kc"], anchors=c["Ks"])  # noqa: E731
        call()
        torch.cuda.synchronize()
        shape = f"B {c['B']} L {c['L']} F {c['F']} Ns {c['Ns']} Kc {c['Kc']} Ks {c['Ks']}"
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
