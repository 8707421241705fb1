#!/usr/bin/env python
"""End-to-end latency per action chunk: dense vs Sparse-WAM, per backend.

    python bench/e2e.py --json e2e.json                       # the three paper presets on CUDA
    python bench/e2e.py --presets fastwam-joint --runs 10
    python bench/e2e.py --device cpu --presets tiny --runs 3 --warmup 1 --dtype float32   # smoke run

Protocol (ALGORITHM.md section 5): batch 1, bf16, the same recorded inputs and
seeds for every variant, ``--warmup`` (5) untimed chunks, ``--runs`` (30)
timed chunks with CUDA events synchronised at both ends, median. A chunk
includes profiling, scoring, selection, packing, merging and the sampler;
model building and compile/graph warm-up are excluded (they happen in the
warm-up chunks).

Variants: dense and Sparse-WAM, each eager, with CUDA graphs, with
torch.compile, and with both (``--backends``; dense optimised = the
fastest dense variant). The
matched speedup compares Sparse-WAM with the dense baseline of the same
backend; ``vs best`` compares it with the fastest dense variant (dense
optimised), ``vs eager`` with dense eager. ``err/dns`` is the relative error of the action chunk against dense
eager, ``err/eag`` against Sparse-WAM eager (graph replay and compiled steps
must reproduce eager sparse inference). The FLOPs-ideal speedup is dense FLOPs / sparse FLOPs, efficiency =
matched speedup / ideal.

Pilot's own overhead per chunk (scoring of every layer, selection, packing:
the index maps, then per sparse step the latents and the context's
per-token tables, and the merge of every sparse step) is timed by running those pieces alone on the
chunk's own tensors, and reported as % of the Sparse-WAM chunk.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import platform
import sys
import time

import torch

import sparse_wam_rt as swr
from sparse_wam_rt import ops
from sparse_wam_rt.cli import Progress, check_fits_in_host_memory, check_writable, parse_device
from sparse_wam_rt.models import build_model, example_inputs, get_preset, preset_names
from sparse_wam_rt.models.flops import chunk_flops
from sparse_wam_rt.pilot import PackPlan, SparseConfig, enable
from sparse_wam_rt.pilot.profiling import ScoreProfiler
from sparse_wam_rt.timing import median_ms

DTYPES = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}
#: (label, sparse?, backend)
#: Cheap backends first: a run cut short still has the eager and graph figures.
VARIANTS = [
    ("dense eager", False, "eager"),
    ("sparse eager", True, "eager"),
    ("dense graphs", False, "graphs"),
    ("sparse graphs", True, "graphs"),
    ("dense compile+graphs", False, "compile+graphs"),
    ("sparse compile+graphs", True, "compile+graphs"),
    ("dense compile", False, "compile"),
    ("sparse compile", True, "compile"),
]


def log(msg: str) -> None:
    print(f"[e2e {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


PILOT_PIECES = ("scoring", "selection", "packing", "merging")


def pilot_overhead_ms(policy, inputs, noise, device, runs: int) -> dict:
    """Median ms of Pilot's pieces of one chunk, each run alone on the chunk's
    tensors: PILOT_PIECES (scoring: one launch per layer), and
    ``scoring_grouped``, the scoring grouped as the engine groups it where CUDA
    graphs record the steps (``SparseConfig.scoring_groups("graphs")``; absent
    where that is one launch per layer too)."""
    engine = policy.engine
    with torch.inference_mode():
        chunk = engine.run_chunk(inputs, noise, mode="sparse", capture=True)
        layers = chunk.captures[0]
        alpha = engine.alpha(device)
        ctx = engine.adapter.prepare(inputs, unconditional=engine.sampler.branches == 2)
        selection = chunk.selection
        step = engine.build_sparse_step(ctx, selection)
        index = step.plan.future_index
        x_f = noise[0]
        v_packed = ops.pack_tokens(x_f, index, check_index=False)
        sparse_steps = len(engine.schedule.sparse_steps)

        def scoring(group_bytes=0, group_layer_bytes=None):
            # Through the engine's profiler, which scores (and groups) as a full step does.
            rows = next(iter(layers.values()))["q_act"].shape[0]
            profiler = ScoreProfiler(alpha, engine.spec.num_layers, rows, group_bytes=group_bytes,
                                     group_layer_bytes=group_layer_bytes)

            def run():
                profiler.reset(alpha)
                for layer, cap in layers.items():
                    profiler.record(layer, cap["q_act"], cap["k_fut"], cap["lse"], cap["scale"])
                profiler.scores()
            return run

        def packing():
            for _ in range(sparse_steps):  # each sparse step makes its index maps and packs with them
                plan = PackPlan(engine.layout, selection, engine.sampler.branches)
                ops.pack_tokens(x_f, plan.future_index, check_index=False)
                plan.pack_context(ctx)

        cache = x_f.clone()  # the full step's velocity stands in; merged into in place, as the engine does

        def merging():
            for _ in range(sparse_steps):
                ops.scatter_merge_(v_packed, cache, index, check_index=False)

        parts = {"scoring": scoring(), "selection": lambda: engine.select(chunk.scores),
                 "packing": packing, "merging": merging}
        groups = engine.config.scoring_groups("graphs")
        if groups[0]:
            parts["scoring_grouped"] = scoring(*groups)
        return {name: median_ms(fn, device, warmup=3, runs=runs)[0] for name, fn in parts.items()}


def pilot_pieces(parts, base, backend):
    """Pilot's pieces (PILOT_PIECES, ms) of a chunk run on ``backend``, and
    whether its scoring piece is the grouped one: grouped where the config
    groups on that backend and the grouped scoring was timed."""
    pieces = {k: parts[k] for k in PILOT_PIECES}
    grouped = base.scoring_groups(backend)[0] > 0 and "scoring_grouped" in parts
    if grouped:
        pieces["scoring"] = parts["scoring_grouped"]
    return pieces, grouped


def summarise(name, cfg, base, results, parts=None) -> dict:
    """The preset's row from the variants measured so far; ``parts``: Pilot's
    pieces in ms (pilot_overhead_ms), read as % of the fastest sparse chunk."""
    kept = base.kept_per_frame
    flops_dense = chunk_flops(cfg, batch=1)["total"]
    flops_sparse = chunk_flops(cfg, kept_per_frame=kept, full_steps=base.full_steps, batch=1)["total"]
    ideal = flops_dense / flops_sparse
    row = dict(preset=name, layers=cfg.num_layers, cache_clean_kv=cfg.cache_clean_kv,
               tokens_per_frame=cfg.tokens_per_frame, kept_per_frame=kept,
               steps=cfg.num_steps, guidance_scale=cfg.guidance_scale, flops_pct=100.0 * flops_sparse / flops_dense,
               ideal_speedup=ideal, variants={})
    dense_eager = results.get("dense eager", {}).get("median_ms")
    dense_best = min((r["median_ms"] for k, r in results.items() if k.startswith("dense") and "median_ms" in r),
                     default=None)
    for label, r in results.items():
        entry = {k: v for k, v in r.items() if k != "actions"}
        if "median_ms" in r and label.startswith("sparse"):
            backend = label.split(" ", 1)[1]
            matched = results.get(f"dense {backend}", {}).get("median_ms")
            entry["speedup_vs_dense_eager"] = dense_eager / r["median_ms"] if dense_eager else None
            entry["speedup_vs_dense_best"] = dense_best / r["median_ms"] if dense_best else None
            entry["speedup_vs_matched_dense"] = matched / r["median_ms"] if matched else None
            entry["efficiency_vs_ideal"] = (entry["speedup_vs_matched_dense"] / ideal
                                            if entry["speedup_vs_matched_dense"] else None)
            for ref_label, key in (("dense eager", "action_rel_err_vs_dense"),
                                   ("sparse eager", "action_rel_err_vs_sparse_eager")):
                if "actions" in results.get(ref_label, {}):
                    a, b = r["actions"].double(), results[ref_label]["actions"].double()
                    entry[key] = float((a - b).norm() / b.norm())
        row["variants"][label] = entry
    sparse_done = [k for k in results if k.startswith("sparse") and "median_ms" in results[k]]
    if parts is not None and sparse_done:
        best = min(sparse_done, key=lambda k: results[k]["median_ms"])
        chunk_ms = results[best]["median_ms"]
        eager_ms = results.get("sparse eager", {}).get("median_ms")
        # The pieces are timed eagerly, one by one: total_pct reads them against the
        # fastest sparse chunk (the strictest reading, though that chunk may replay
        # graphs), total_pct_vs_sparse_eager against the eager chunk (like for like).
        # Scoring as that chunk's backend runs it: grouped where CUDA graphs record.
        backend = best.split(" ", 1)[1]
        pieces, grouped = pilot_pieces(parts, base, backend)
        eager_pieces, _ = pilot_pieces(parts, base, "eager")
        how = f"grouped as the engine does on {backend}" if grouped else "one launch per layer"
        row["pilot_overhead"] = dict(reference_variant=best, chunk_ms=chunk_ms, parts_ms=pieces,
                                     parts_timed=f"eagerly, each piece alone; scoring {how}",
                                     scoring_per_layer_ms=parts["scoring"],
                                     parts_pct={k: 100.0 * v / chunk_ms for k, v in pieces.items()},
                                     total_pct=100.0 * sum(pieces.values()) / chunk_ms,
                                     total_pct_vs_sparse_eager=(100.0 * sum(eager_pieces.values()) / eager_ms
                                                                if eager_ms else None))
    return row


def bench_preset(name: str, args, device, dtype, on_update=lambda row: None) -> dict:
    cfg = get_preset(name)
    if args.clean_kv_cache is not None:
        cfg = cfg.replace(cache_clean_kv=args.clean_kv_cache)
    log(f"{name}: building the model ({cfg.num_layers} layers) on {device} in {args.dtype}"
        + (", clean tokens' K/V cached per chunk" if cfg.cache_clean_kv else ""))
    model = build_model(cfg, seed=args.seed, device=device, dtype=dtype).eval()
    g = torch.Generator().manual_seed(args.seed + 1)
    inputs = example_inputs(cfg, 1, generator=g, device=device)
    base = SparseConfig.for_preset(name, scoring_group_bytes=args.scoring_group_bytes)
    variants = [v for v in VARIANTS if v[2] in args.backends]
    noise = None
    results = {}
    parts = None  # Pilot's pieces, ms (pilot_overhead_ms)
    for label, sparse, backend in variants:
        torch._dynamo.reset()
        policy = enable(model, base.replace(backend=backend))
        noise = policy.engine.initial_noise(1, torch.Generator().manual_seed(args.seed + 2))
        run = (lambda p=policy, n=noise: p.sample(inputs, noise=n)) if sparse else \
              (lambda p=policy, n=noise: p.sample_dense(inputs, noise=n))
        log(f"{name}: {label}: {args.warmup} warm-up + {args.runs} timed chunks")
        # A line every 30 s while a variant runs (compiling, or chunks on a CPU, can take minutes).
        progress = Progress(args.warmup + 1 + args.runs, "lines", label=f"[e2e] {name}: {label}", every_s=30.0)
        try:
            for _ in range(args.warmup):
                run()
                progress.step("chunks")
            memory = _memory_window(device)
            # One untimed chunk inside the window: the window's release sends the
            # cached blocks back, and the first chunk after it allocates anew.
            run()
            progress.step("chunks")
            ms, samples = median_ms(run, device, warmup=0, runs=args.runs, progress=lambda: progress.step("chunks"))
            held = memory()  # before the chunk below, whose outputs would count as held between chunks
            out = run()
            results[label] = dict(median_ms=ms, min_ms=min(samples), max_ms=max(samples), **held,
                                  actions=out.actions.float().cpu())
            # Not kept past this variant: alive through the next variant's window, its
            # chunk (future latents and actions) would count in that variant's peak.
            del out
        except Exception as err:  # record and go on: one failing backend must not hide the rest
            log(f"{name}: {label} FAILED: {type(err).__name__}: {err}")
            results[label] = dict(error=f"{type(err).__name__}: {err}")
        reserved = results[label].get("peak_reserved_gib")
        log(f"{name}: {label}: {results[label].get('median_ms', float('nan')):.2f} ms"
            + (f", peak reserved {reserved:.3f} GiB" if reserved is not None and not math.isnan(reserved) else ""))
        # Each variant is measured alone: the last one's graphs and caches are gone before the next.
        del policy, run
        _release(device)
        if parts is None and label.startswith("sparse") and "median_ms" in results[label]:
            # Pilot's pieces, once, right after the first sparse variant (so that a run cut
            # short by a time limit still has them); eagerly, one by one, on a fresh eager
            # policy's tensors. They are read against the fastest sparse chunk so far.
            log(f"{name}: Pilot's pieces (scoring, selection, packing, merging), eager")
            eager_policy = enable(model, base.replace(backend="eager"))
            parts = pilot_overhead_ms(eager_policy, inputs, noise, device, runs=max(5, args.runs // 3))
            del eager_policy
            _release(device)
        on_update(summarise(name, cfg, base, results, parts))
    row = summarise(name, cfg, base, results, parts)
    del model
    _release(device)
    return row


def _release(device) -> None:
    gc.collect()
    if device.type == "cuda":
        torch.cuda.empty_cache()


def _memory_window(device):
    """Starts a peak-memory window; the returned callable reads it.

    ``peak_gib``: the most memory held by live tensors (torch's
    ``max_memory_allocated``); replayed CUDA graphs allocate nothing, so their
    intermediates don't show there. ``peak_reserved_gib``: the most memory the
    caching allocator held, graph pools included: the process's footprint, in
    whole allocator segments (2 MiB for small blocks). The sparse <= dense
    memory target is read on both (bench/RESULTS.md): the first shows what
    the engine's tensors need, the second what the process holds.
    ``live_between_chunks_gib``: what stays allocated between chunks (weights,
    static buffers, graph outputs). Cached blocks
    left by the warm-up are released first, so the window sees only what the
    timed chunks need (weights included).
    """
    if device.type != "cuda":
        return lambda: dict(peak_gib=None, peak_reserved_gib=None)
    torch.cuda.synchronize(device)
    _release(device)
    torch.cuda.reset_peak_memory_stats(device)
    return lambda: dict(peak_gib=torch.cuda.max_memory_allocated(device) / 2**30,
                        peak_reserved_gib=torch.cuda.max_memory_reserved(device) / 2**30,
                        live_between_chunks_gib=torch.cuda.memory_allocated(device) / 2**30)


def _fmt(x, width: int, spec: str, suffix: str = "") -> str:
    text = "-" if x is None else format(x, spec) + suffix
    return f"{text:>{width}}"


def print_table(rows) -> None:
    print(f"{'preset':<15} {'variant':<22} {'ms/chunk':>9} {'vs eager':>8} {'vs best':>8} {'vs matched':>10} "
          f"{'ideal':>6} {'eff':>5} {'peak GiB':>8} {'rsv GiB':>8} {'err/dns':>8} {'err/eag':>8}")
    for row in rows:
        for label, v in row["variants"].items():
            if "error" in v:
                print(f"{row['preset']:<15} {label:<22} FAILED {v['error'][:60]}")
                continue
            sparse = label.startswith("sparse")
            print(f"{row['preset']:<15} {label:<22} {v['median_ms']:>9.2f} "
                  f"{_fmt(v.get('speedup_vs_dense_eager'), 8, '.2f', 'x')} "
                  f"{_fmt(v.get('speedup_vs_dense_best'), 8, '.2f', 'x')} "
                  f"{_fmt(v.get('speedup_vs_matched_dense'), 10, '.2f', 'x')} "
                  f"{_fmt(row['ideal_speedup'] if sparse else None, 6, '.2f')} "
                  f"{_fmt(v.get('efficiency_vs_ideal'), 5, '.2f')} {_fmt(v.get('peak_gib'), 8, '.3f')} "
                  f"{_fmt(v.get('peak_reserved_gib'), 8, '.3f')} "
                  f"{_fmt(v.get('action_rel_err_vs_dense'), 8, '.1e')} "
                  f"{_fmt(v.get('action_rel_err_vs_sparse_eager'), 8, '.1e')}")
        if "pilot_overhead" in row:
            o = row["pilot_overhead"]
            parts = ", ".join(f"{k} {v:.2f}%" for k, v in o["parts_pct"].items())
            vs_eager = o.get("total_pct_vs_sparse_eager")
            print(f"{row['preset']:<15} Pilot overhead ({o['reference_variant']}): {o['total_pct']:.2f}% "
                  f"of the chunk ({parts}; {o['parts_timed']})"
                  + ("" if vs_eager is None else f"; {vs_eager:.2f}% of sparse eager"))
        print(f"{row['preset']:<15} FLOPs {row['flops_pct']:.1f}% of dense, ideal speedup {row['ideal_speedup']:.2f}x")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--presets", default="cosmos3-edge,cosmos3-nano,fastwam-joint",
                        help="comma-separated presets (default: %(default)s)")
    parser.add_argument("--device", default="cuda", help="device to time on (default: %(default)s)")
    parser.add_argument("--dtype", default="bfloat16", choices=list(DTYPES))
    parser.add_argument("--backends", default="eager,graphs,compile,compile+graphs",
                        help="comma-separated subset of eager,graphs,compile,compile+graphs")
    parser.add_argument("--warmup", type=int, default=5, help="untimed chunks first (default: %(default)s)")
    parser.add_argument("--runs", type=int, default=30, help="timed chunks; the median is reported (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the weights, inputs and noise (default: %(default)s)")
    parser.add_argument("--scoring-group-bytes", type=int, default=None, metavar="N",
                        help="SparseConfig.scoring_group_bytes of the Sparse-WAM variants (0: one scoring "
                             "launch per layer; default: the engine's, which groups small layers with CUDA "
                             "graphs only)")
    cache = parser.add_mutually_exclusive_group()
    cache.add_argument("--no-clean-kv-cache", dest="clean_kv_cache", action="store_false", default=None,
                       help="run every step over the clean tokens too, in both policies (WAMConfig."
                            "cache_clean_kv=False; default: the preset's)")
    cache.add_argument("--clean-kv-cache", dest="clean_kv_cache", action="store_true", default=None,
                       help="compute the step-invariant clean tokens' keys and values once per chunk, in both "
                            "policies (WAMConfig.cache_clean_kv=True; default: the preset's)")
    parser.add_argument("--json", default=None, help="write the figures here")
    args = parser.parse_args(argv)
    args.backends = tuple(b.strip() for b in args.backends.split(",") if b.strip())
    known = tuple(dict.fromkeys(backend for _, _, backend in VARIANTS))
    unknown = [b for b in args.backends if b not in known]
    if unknown or not args.backends:
        parser.error(f"--backends: expected a comma-separated subset of {','.join(known)}, got {args.backends!r}")
    args.preset_list = tuple(n.strip() for n in args.presets.split(",") if n.strip())
    missing = [n for n in args.preset_list if n not in preset_names()]
    if missing or not args.preset_list:
        parser.error(f"--presets: {f'unknown {missing}' if missing else 'none given'}; "
                     f"known: {', '.join(preset_names())}")
    try:
        check_writable(args.json, "--json")
    except ValueError as err:
        parser.error(str(err))
    if args.scoring_group_bytes is not None and args.scoring_group_bytes < 0:
        parser.error(f"--scoring-group-bytes must be >= 0, got {args.scoring_group_bytes}")
    if args.runs < 1 or args.warmup < 0:
        parser.error(f"--runs must be >= 1 and --warmup >= 0, got {args.runs} and {args.warmup}")
    try:
        device = parse_device(args.device)
    except ValueError as err:
        parser.error(f"{err}; use --device cpu for a smoke run")
    if device.type == "cuda":
        torch.cuda.set_device(device)  # streams, graph capture and library handles on the device asked for
    if device.type == "cpu":
        for name in args.preset_list:  # before any run: a preset too big for this host would fail late
            cfg = get_preset(name)
            try:
                check_fits_in_host_memory(cfg, "--presets", remedy="use --device cuda, or --presets tiny for a "
                                                                   "smoke run")
            except ValueError as err:
                parser.error(str(err))
    if device.type != "cuda":
        dropped = [b for b in args.backends if "graphs" in b]
        args.backends = tuple(b for b in args.backends if "graphs" not in b)
        if dropped:
            log(f"--device {device}: leaving out {', '.join(dropped)} (CUDA graphs need a GPU)")
        if not args.backends:
            parser.error(f"--backends {','.join(dropped)}: every one needs CUDA graphs, which need a GPU")
    meta = dict(date=time.strftime("%Y-%m-%d"), torch=torch.__version__, sparse_wam_rt=swr.__version__,
                device=torch.cuda.get_device_name(device) if device.type == "cuda" else platform.processor() or "cpu",
                dtype=args.dtype, warmup=args.warmup, runs=args.runs, command=" ".join(sys.argv),
                cuda_kernels=ops.cuda_kernels_built())
    rows = []

    def save(partial=None):
        # Written after every variant: a run stopped at its time limit keeps what it measured.
        if args.json:
            with open(args.json, "w") as fh:
                json.dump(dict(meta=meta, presets=rows + ([partial] if partial else [])), fh, indent=2)

    for name in args.preset_list:
        rows.append(bench_preset(name, args, device, DTYPES[args.dtype], on_update=save))
        save()
    print_table(rows)
    if args.json:
        log(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
