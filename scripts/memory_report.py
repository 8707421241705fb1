#!/usr/bin/env python
"""What Sparse-WAM keeps allocated on the GPU that dense inference does not.

    python scripts/memory_report.py --preset cosmos3-edge --backends graphs,compile+graphs [--top 15]
    python scripts/memory_report.py --preset fastwam-joint --backends graphs --chunks 37 --window 32 --release
        (bench/e2e.py's protocol: 5 warm-up chunks, the cache emptied, then a window of 32 chunks:
        one untimed, 30 timed, one whose actions are kept; its peak is read over the window)

For each backend, builds a fresh dense policy and a fresh Sparse-WAM policy in
turn (as bench/e2e.py does), runs two chunks of each with the CUDA allocator
recording Python stacks, and then reads what is still allocated between
chunks: weights, static graph buffers, graph outputs, caches. The blocks are
grouped by their innermost allocation frame inside sparse_wam_rt
(file:line function), and the sites where the two differ are printed,
largest difference first, with the totals and the peaks. Then the same for
what was live at each policy's peak, rebuilt from the allocator's trace of
allocations and frees (peak_from_trace), with the allocation that set it,
twice: over the whole run (the first chunk records the graphs: the capture's
peak) and over the last chunk alone (the steady-state peak, which is what
bench/e2e.py's timed "peak" reads and the "sparse peak <= dense peak"
comparison is made on).
Diagnostics only: recording stacks slows every allocation, so do not time
anything here.
"""

from __future__ import annotations

import argparse
import collections
import gc
import os
import sys

import torch

from sparse_wam_rt.models import build_model, example_inputs, get_preset
from sparse_wam_rt.pilot import SparseConfig, enable

PACKAGE_DIR = os.sep + "sparse_wam_rt" + os.sep
TRACE_ENTRIES = 1_000_000  # allocator trace entries kept; a full buffer has lost its oldest


def site_of(frames: list[dict]) -> str:
    """The innermost sparse_wam_rt frame of an allocation (frames run innermost first)."""
    for fr in frames:
        if PACKAGE_DIR in fr.get("filename", ""):
            return f"{fr['filename'].rsplit(PACKAGE_DIR, 1)[1]}:{fr.get('line')} {fr.get('name')}"
    return "(outside sparse_wam_rt)" if frames else "(no stack recorded)"


def by_site(blocks: dict) -> collections.Counter:
    """Bytes of {address: (bytes, site)} blocks, summed per allocation site."""
    sites: collections.Counter = collections.Counter()
    for size, site in blocks.values():
        sites[site] += size
    return sites


def peak_from_trace(live: dict, events: list[dict]) -> dict:
    """The moment of most allocated bytes in an allocator trace, and what was live then.

    Args:
        live: {address: (bytes, site)} of the blocks allocated when the trace
            starts (it is not modified).
        events: the trace's entries after that moment, oldest first, as in
            ``torch.cuda.memory._snapshot()["device_traces"][device]``: an
            ``alloc`` adds a block, a ``free_requested`` removes it (the
            allocator's allocated-bytes statistic drops then, not at
            ``free_completed``); other actions do not change it.

    Returns:
        dict(peak=bytes, sites=Counter of live bytes per site at the peak,
        setter=site of the allocation that reached it, or "(before the trace)").
    """
    def replay(stop: int | None):
        blocks = dict(live)
        total = sum(size for size, _ in blocks.values())
        best, best_at = total, -1
        for i, ev in enumerate(events if stop is None else events[:stop + 1]):
            if ev["action"] == "alloc":
                blocks[ev["addr"]] = (ev["size"], site_of(ev.get("frames", [])))
                total += ev["size"]
                if total > best:
                    best, best_at = total, i
            elif ev["action"] == "free_requested" and ev["addr"] in blocks:
                total -= blocks.pop(ev["addr"])[0]
        return best, best_at, blocks

    peak, at, _ = replay(None)
    _, _, blocks = replay(at)  # at == -1 (no allocation above the start): replays nothing
    setter = site_of(events[at].get("frames", [])) if at >= 0 else "(before the trace)"
    return dict(peak=peak, sites=by_site(blocks), setter=setter)


def allocator_state() -> tuple[dict, list[dict]]:
    """One allocator snapshot: {address: (bytes, site)} of every allocated block,
    and the current device's trace (oldest first; [] if none is recorded)."""
    snap = torch.cuda.memory._snapshot()
    blocks = {}
    for seg in snap["segments"]:
        for blk in seg["blocks"]:
            if blk["state"] == "active_allocated":
                # Requested bytes, as the trace's entries give them (the allocator's
                # statistics count rounded block sizes: a rebuilt peak can differ
                # from max_memory_allocated() by that rounding).
                blocks[blk["address"]] = (blk.get("requested_size", blk["size"]), site_of(blk.get("frames", [])))
    traces, dev = snap.get("device_traces", []), torch.cuda.current_device()
    return blocks, (list(traces[dev]) if dev < len(traces) else [])


def reserved_by_pool() -> list[tuple[str, int, int, int]]:
    """The allocator's segments now, grouped: (what, segments, reserved bytes,
    allocated bytes), largest first. A CUDA graph's private pool is its own
    group; other segments group by the stream they were allocated for (the
    main stream, or the side stream StaticStep's warm-ups run on)."""
    groups: dict = {}
    for seg in torch.cuda.memory._snapshot()["segments"]:
        pool = tuple(seg.get("segment_pool_id") or (0, 0))
        key = f"graph pool {pool}" if pool != (0, 0) else f"stream {seg.get('stream', 0):#x}"
        n, total, used = groups.get(key, (0, 0, 0))
        groups[key] = (n + 1, total + seg["total_size"], used + seg.get("allocated_size", 0))
    return sorted(((k, *v) for k, v in groups.items()), key=lambda g: -g[2])


def measure(model, inputs, config: SparseConfig, sparse: bool, chunks: int, window: int = 1,
            release: bool = False) -> dict:
    """Runs ``chunks`` chunks on a fresh policy; the allocator's view afterwards.

    ``at_peak`` is rebuilt over the whole run (the first chunk records the
    graphs, so that is the capture's peak); ``at_chunk_peak`` over the last
    ``window`` chunks alone, each chunk's output dropped before the next, as
    bench/e2e.py's timed chunks run: the steady-state peak that its "peak"
    column reads. ``release``: empty the allocator's cache before that
    window, as bench/e2e.py does before its timed chunks.
    """
    gc.collect()
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    start_live, start_trace = allocator_state()
    policy = enable(model, config)
    noise = policy.engine.initial_noise(1, torch.Generator().manual_seed(2))
    run = (lambda: policy.sample(inputs, noise=noise)) if sparse else \
          (lambda: policy.sample_dense(inputs, noise=noise))
    window = max(1, min(window, chunks - 1)) if chunks > 1 else 1
    for _ in range(chunks - window):
        run()
    gc.collect()
    torch.cuda.synchronize()
    whole_peak = torch.cuda.max_memory_allocated()
    whole_reserved = torch.cuda.max_memory_reserved()  # both peaks over the whole run, as peak_allocated
    if release:
        torch.cuda.empty_cache()
    chunk_live, chunk_trace = allocator_state()
    torch.cuda.reset_peak_memory_stats()
    for _ in range(window):
        out = run()
        del out
    gc.collect()
    torch.cuda.synchronize()
    chunk_peak = torch.cuda.max_memory_allocated()
    live, events = allocator_state()
    pools = reserved_by_pool()
    truncated = len(events) >= TRACE_ENTRIES
    result = dict(sites=by_site(live), allocated=torch.cuda.memory_allocated(),
                  peak_allocated=max(whole_peak, chunk_peak), chunk_peak_allocated=chunk_peak,
                  peak_reserved=max(whole_reserved, torch.cuda.max_memory_reserved()), pools=pools,
                  at_peak=None if truncated else peak_from_trace(start_live, events[len(start_trace):]),
                  at_chunk_peak=None if truncated or chunks < 2
                  else peak_from_trace(chunk_live, events[len(chunk_trace):]))
    del policy, run
    return result


def mib(n: float) -> str:
    return f"{n / 2**20:10.3f}"


def print_site_diff(dense: dict, sparse: dict, top: int) -> None:
    """The sites whose bytes differ, largest difference first."""
    diff = {s: sparse.get(s, 0) - dense.get(s, 0) for s in set(dense) | set(sparse)}
    print(f"  {'sparse - dense':>14} {'dense':>10} {'sparse':>10}  allocation site")
    for s in sorted(diff, key=lambda s: -abs(diff[s]))[:top]:
        if diff[s] == 0:
            break
        print(f"  {mib(diff[s]):>14} {mib(dense.get(s, 0))} {mib(sparse.get(s, 0))}  {s}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="cosmos3-edge")
    p.add_argument("--backends", default="graphs,compile+graphs",
                   help="comma-separated SparseConfig backends (eager, graphs, compile, compile+graphs)")
    p.add_argument("--chunks", type=int, default=2, help="chunks per policy before reading (>= 1)")
    p.add_argument("--top", type=int, default=15, help="sites to print per backend")
    p.add_argument("--window", type=int, default=1,
                   help="chunks in the steady-state window (the last ones; bench/e2e.py's window has 32)")
    p.add_argument("--release", action="store_true",
                   help="empty the allocator's cache before the window, as bench/e2e.py does")
    args = p.parse_args(argv)
    if args.chunks < 1:
        p.error(f"--chunks must be >= 1, got {args.chunks}")
    if not 1 <= args.window < max(2, args.chunks):
        p.error(f"--window must be in [1, --chunks - 1], got {args.window} with --chunks {args.chunks}")
    if not torch.cuda.is_available():
        print("memory_report: needs a CUDA device", file=sys.stderr)
        return 2
    cfg = get_preset(args.preset)
    model = build_model(cfg, seed=0, device="cuda", dtype=torch.bfloat16).eval()
    inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(1), device="cuda")
    base = SparseConfig.for_preset(args.preset)
    torch.cuda.memory._record_memory_history(max_entries=TRACE_ENTRIES)
    print(f"memory_report: {args.preset} on {torch.cuda.get_device_name()}, bf16, batch 1, "
          f"{args.chunks} chunks per policy; MiB")
    for backend in [b for b in args.backends.split(",") if b]:
        torch._dynamo.reset()
        config = base.replace(backend=backend)
        dense = measure(model, inputs, config, sparse=False, chunks=args.chunks, window=args.window,
                        release=args.release)
        sparse = measure(model, inputs, config, sparse=True, chunks=args.chunks, window=args.window,
                         release=args.release)
        print(f"\n{backend}: live between chunks dense {mib(dense['allocated'])}, sparse {mib(sparse['allocated'])}"
              f" ({mib(sparse['allocated'] - dense['allocated'])}); peak allocated {mib(dense['peak_allocated'])}"
              f" / {mib(sparse['peak_allocated'])}; peak reserved {mib(dense['peak_reserved'])}"
              f" / {mib(sparse['peak_reserved'])}")
        print_site_diff(dense["sites"], sparse["sites"], args.top)
        for name, result in (("dense", dense), ("sparse", sparse)):
            print(f"  {name}: reserved now, by pool (segments, reserved, allocated): " + "; ".join(
                f"{what} {n}, {mib(total).strip()}, {mib(used).strip()}" for what, n, total, used in result["pools"]))
        if dense["at_peak"] is None or sparse["at_peak"] is None:
            print(f"  at the peaks: the allocator trace filled its {TRACE_ENTRIES} entries; not rebuilt")
            continue
        for key, what in (("at_peak", "at the peaks of the whole run (the capture's)"),
                          ("at_chunk_peak", f"at the peaks of the last {args.window} chunk(s) (the timed, steady-state peak)")):
            dp, sp = dense[key], sparse[key]
            if dp is None or sp is None:
                continue
            print(f"  {what}, rebuilt from the trace: dense {mib(dp['peak'])}, sparse {mib(sp['peak'])}"
                  f" ({mib(sp['peak'] - dp['peak'])}); reached by dense {dp['setter']}, sparse {sp['setter']}:")
            if key == "at_chunk_peak":
                # The allocator's own statistic counts whole blocks (a request served by a
                # free block too small to split counts all of it); the rebuild counts
                # requested bytes. A gap between the two differences is that rounding.
                dc, sc = dense["chunk_peak_allocated"], sparse["chunk_peak_allocated"]
                print(f"  (max_memory_allocated over that window, as bench/e2e.py reads it: dense {mib(dc)},"
                      f" sparse {mib(sc)} ({mib(sc - dc)}))")
            print_site_diff(dp["sites"], sp["sites"], args.top)
    torch.cuda.memory._record_memory_history(enabled=None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
