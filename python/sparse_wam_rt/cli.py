"""Command line: ``python -m sparse_wam_rt demo|presets``.

``demo`` runs dense and Sparse-WAM inference of a reference WAM on the same
seeded inputs and prints one table: median latency per action chunk,
speedup, FLOPs as % of dense, relative error of the sparse action chunk (and
future latents) against the dense one, mean cross-step and cross-frame
attention overlap (from a separate diagnostic chunk that profiles every step
densely, off the timed path), and tokens kept per frame. ``--json`` writes the
same figures under stable keys; ``--heatmap`` writes a PNG of each future
frame's scores with its kept tokens framed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import statistics
import sys
import time

import torch

from .pilot.graphs import BACKENDS
from .timing import timed

__all__ = ["main", "build_parser", "run_demo", "Progress", "check_writable", "parse_device", "check_fits_in_host_memory"]

_DTYPES = {"float32": torch.float32, "bfloat16": torch.bfloat16, "float16": torch.float16}


class Progress:
    """Progress on stderr (no dependency).

    ``mode``: ``"bar"``, a one-line bar redrawn at each step (for a terminal);
    ``"lines"``, a plain line ``label: done/total note (elapsed)`` at most
    every ``every_s`` seconds (for a log: a short run writes nothing); or
    ``"off"``. ``True`` / ``False`` stand for ``"bar"`` / ``"off"``.
    ``clock``: seconds, for the lines' pacing and elapsed times.
    """

    def __init__(self, total: int, mode="bar", label: str = "", width: int = 28, stream=None,
                 every_s: float = 10.0, clock=time.perf_counter):
        mode = {True: "bar", False: "off"}.get(mode, mode)
        if mode not in ("bar", "lines", "off"):
            raise ValueError(f"Progress mode must be 'bar', 'lines' or 'off', got {mode!r}")
        self.total, self.mode, self.label, self.width = max(total, 1), mode, label, width
        self.stream = stream or sys.stderr
        self.every_s, self.done, self._clock = every_s, 0, clock
        self._t0 = self._last = clock()
        self._wrote = False

    @property
    def enabled(self) -> bool:
        """Whether anything may be written (mode is not ``"off"``)."""
        return self.mode != "off"

    def step(self, note: str = "") -> None:
        """Advances by one and redraws (bar) or logs (lines, when due)."""
        self.done += 1
        if self.mode == "bar":
            filled = self.width * self.done // self.total
            bar = "#" * filled + "." * (self.width - filled)
            self.stream.write(f"\r{self.label} [{bar}] {self.done}/{self.total} {note:<12}")
        elif self.mode == "lines":
            now = self._clock()
            if now - self._last < self.every_s and not (self._wrote and self.done >= self.total):
                return
            self._last, self._wrote = now, True
            self.stream.write(f"{self.label}: {self.done}/{self.total} {note} ({now - self._t0:.0f} s)\n")
        else:
            return
        self.stream.flush()

    def close(self) -> None:
        """Ends the bar's line."""
        if self.mode == "bar":
            self.stream.write("\n")
            self.stream.flush()


def _int_list(text: str) -> tuple[int, ...]:
    try:
        steps = tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated step numbers, got {text!r}") from None
    if not steps:
        raise argparse.ArgumentTypeError(f"expected at least one step number, got {text!r}")
    return steps


def _seed(text: str) -> int:
    try:
        seed = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if not 0 <= seed < 2**32:  # chunk i's inputs are drawn with seed * 100003 + i + 1, within 64 bits
        raise argparse.ArgumentTypeError(f"expected 0 <= seed < 2**32, got {seed}")
    return seed


def parse_device(text: str, flag: str = "--device") -> torch.device:
    """A CPU or CUDA device from a command-line value, a CUDA one always with
    its index (``cuda`` is the current device); ``ValueError`` naming ``flag``
    otherwise."""
    try:
        device = torch.device(text)
    except RuntimeError:
        device = None
    if device is None or device.type not in ("cpu", "cuda"):
        raise ValueError(f"{flag}: expected cpu, cuda or cuda:N, got {text!r}")
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"{flag} {text}: no CUDA device is available")
        # Always with an index: torch.cuda.set_device and per-device timing refuse a bare "cuda".
        index = torch.cuda.current_device() if device.index is None else device.index
        if index >= torch.cuda.device_count():
            raise ValueError(f"{flag} {text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
        device = torch.device("cuda", index)
    return device


def check_writable(path: str | None, flag: str) -> None:
    """Refuses, before a long run, an output path that names a folder, or whose
    folder is missing or read-only."""
    if not path:
        return
    if os.path.isdir(path) or path.endswith((os.sep, "/")):
        raise ValueError(f"{flag} {path}: is a folder; expected a file path, e.g. {os.path.join(path, 'out')}")
    folder = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(folder):
        raise ValueError(f"{flag} {path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK) or (os.path.exists(path) and not os.access(path, os.W_OK)):
        raise ValueError(f"{flag} {path}: not writable")


def _physical_memory() -> int | None:
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def check_fits_in_host_memory(cfg, flag: str,
                              remedy: str = "add --scaled (the same layout, narrower and shallower) or use "
                                            "--device cuda") -> None:
    """On the CPU, refuses (``ValueError`` naming ``flag``, ending with
    ``remedy``) a preset whose weights alone would not fit in this machine's
    memory (build_model draws them in float32, then casts them one at a time)."""
    from .models.wam import JointWAM

    with torch.device("meta"):
        params = sum(p.numel() for p in JointWAM(cfg).parameters())
    need = params * 4
    have = _physical_memory()
    if have is not None and need > 0.8 * have:
        raise ValueError(f"{flag} {cfg.name}: its {params / 1e9:.2f} B weights take {need / 2**30:.1f} GiB to build "
                         f"(drawn in float32), this machine has {have / 2**30:.1f} GiB: {remedy}")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with the ``demo`` and ``presets`` subcommands."""
    from .models.presets import preset_names

    parser = argparse.ArgumentParser(
        prog="python -m sparse_wam_rt",
        description="Sparse-WAM / Pilot: action-guided sparse inference for world action models.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    demo = sub.add_parser(
        "demo", help="dense vs Sparse-WAM inference on the same seeded inputs (one table)",
        description="Runs dense and Sparse-WAM inference of a reference WAM (seeded random weights) on "
                    "the same seeded inputs and prints latency, speedup, FLOPs, errors, attention overlaps "
                    "and tokens kept per frame.")
    demo.add_argument("--preset", default="tiny", choices=preset_names(), help="model preset (default: tiny)")
    demo.add_argument("--scaled", action="store_true",
                      help="use a CPU-sized copy of the preset (same structure, budgets scaled to its Ns)")
    demo.add_argument("--device", default="cpu", help="torch device (default: cpu)")
    demo.add_argument("--dtype", default="float32", choices=list(_DTYPES), help="model dtype (default: float32)")
    demo.add_argument("--core", type=int, default=None, help="Kc core tokens per frame (default: the preset's)")
    demo.add_argument("--anchors", type=int, default=None, help="Ks shared anchors per frame (default: the preset's)")
    demo.add_argument("--full-steps", type=_int_list, default=None, metavar="K,K,...",
                      help="denoising steps that run dense and refresh the selection (default: 0)")
    demo.add_argument("--steps", type=int, default=None, help="denoising steps (default: the preset's)")
    demo.add_argument("--chunks", type=int, default=None,
                      help="timed action chunks (default: 5 on the CPU, 30 on CUDA as in the paper)")
    demo.add_argument("--warmup", type=int, default=None,
                      help="untimed warm-up chunks per mode (default: 1 on the CPU, 5 on CUDA)")
    demo.add_argument("--batch", type=int, default=1, help="samples per chunk (default: 1)")
    demo.add_argument("--seed", type=_seed, default=0,
                      help="seed of the weights, inputs and noise, 0 <= seed < 2**32 (default: 0)")
    demo.add_argument("--json", metavar="PATH", default=None, help="write the figures as JSON")
    demo.add_argument("--heatmap", metavar="PATH", default=None,
                      help="write a PNG of each future frame's core scores with the kept tokens framed "
                           "(first sample of the first timed chunk)")
    demo.add_argument("--backend", choices=BACKENDS, default="auto",
                      help="execution of the fixed-shape steps, dense and sparse alike (default: auto, "
                           "compile+graphs on a GPU, falling back to graphs for a step that fails to "
                           "compile; eager on the CPU)")
    demo.add_argument("--progress", choices=("auto", "on", "off"), default="auto",
                      help="progress on stderr, one step a chunk (auto: a bar when stderr is a terminal, "
                           "else a line every 10 s; on: the bar)")
    demo.set_defaults(handler=run_demo)
    presets = sub.add_parser("presets", help="list the model presets and their paper settings")
    presets.set_defaults(handler=list_presets)
    return parser


def list_presets(args) -> dict:
    """Prints one line per preset: shapes, sampler and paper budgets."""
    from .models.presets import PRESETS
    from .pilot.config import PAPER_SETTINGS

    for name, cfg in PRESETS.items():
        s = PAPER_SETTINGS[name]
        print(f"{name:14s} L={cfg.num_layers:<3d} hidden={cfg.video_hidden}/{cfg.action_hidden} "
              f"heads={cfg.num_heads}/{cfg.num_kv_heads}x{cfg.head_dim} Ns={cfg.tokens_per_frame} "
              f"F={cfg.future_frames} H={cfg.action_horizon} steps={cfg.num_steps} w={cfg.guidance_scale} "
              f"Kc/Ks={s['core']}/{s['anchors']}")
    return {}


def _rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.double() - b.double()).norm() / b.double().norm().clamp_min(1e-30))


#: Settings fields as the demo's flags spell them (for error messages).
_FLAG_OF = (("SparseConfig: core + anchors", "--core + --anchors"), ("SparseConfig.core", "--core"),
            ("SparseConfig.anchors", "--anchors"), ("SparseConfig.full_steps", "--full-steps"),
            ("SparseConfig.backend", "--backend"), ("SamplerConfig.num_steps", "--steps"))


@contextlib.contextmanager
def _settings_named_by_flags():
    """Re-raises a settings error (ValueError / TypeError) with the fields it
    names spelled as the demo's flags."""
    try:
        yield
    except (ValueError, TypeError) as err:
        text = str(err)
        for field, flag in _FLAG_OF:
            text = text.replace(field, flag)
        if text == str(err):
            raise
        raise type(err)(text) from err


def _sparse_config(args, cfg, base_name):
    from .models.presets import get_preset
    from .pilot.config import PAPER_SETTINGS, SparseConfig

    paper = dict(PAPER_SETTINGS[base_name])
    if args.scaled:
        # Keep the paper's budget as a fraction of Ns on the smaller frames.
        ratio = cfg.tokens_per_frame / get_preset(base_name).tokens_per_frame
        paper["core"] = max(1, round(paper["core"] * ratio))
        paper["anchors"] = max(0, round(paper["anchors"] * ratio))
        paper["informative_layers"] = min(paper.get("informative_layers", 6), cfg.num_layers)
    if args.core is not None:
        paper["core"] = args.core
    if args.anchors is not None:
        paper["anchors"] = args.anchors
    if args.full_steps is not None:
        paper["full_steps"] = args.full_steps
    paper["backend"] = args.backend
    return SparseConfig(**paper)


def run_demo(args) -> dict:
    """Runs the demo for parsed ``args``; prints the table and returns the figures."""
    from .heatmap import render_selection_heatmap, write_png
    from .models.flops import chunk_flops
    from .models.presets import build_model, example_inputs, get_preset, scaled_down
    from .pilot.measures import core_score_maps, cross_frame_overlap, cross_step_overlap
    from .pilot.policy import enable
    from .pilot.schedule import SamplerConfig

    from .pilot.graphs import resolve_backend

    device, dtype = parse_device(args.device), _DTYPES[args.dtype]
    try:
        resolve_backend(args.backend, device)
    except ValueError as err:
        raise ValueError(f"--backend {args.backend}: {err}") from None
    check_writable(args.json, "--json")
    check_writable(args.heatmap, "--heatmap")
    on_gpu = device.type == "cuda"
    if on_gpu:
        torch.cuda.set_device(device)  # the graphs backends capture on the current device
    args.chunks = args.chunks if args.chunks is not None else (30 if on_gpu else 5)
    args.warmup = args.warmup if args.warmup is not None else (5 if on_gpu else 1)
    for name in ("chunks", "batch", "steps"):
        if getattr(args, name) is not None and getattr(args, name) < 1:
            raise ValueError(f"--{name} must be >= 1, got {getattr(args, name)}")
    if args.warmup < 0:
        raise ValueError(f"--warmup must be >= 0, got {args.warmup}")
    cfg = get_preset(args.preset)
    if args.scaled:
        cfg = scaled_down(cfg)
    if device.type == "cpu":
        check_fits_in_host_memory(cfg, "--preset")
    with _settings_named_by_flags():
        sampler = SamplerConfig(num_steps=cfg.num_steps if args.steps is None else args.steps, shift=cfg.shift,
                                guidance_scale=cfg.guidance_scale)
        sparse = _sparse_config(args, cfg, args.preset)
    runs = 2 * (args.warmup + args.chunks) + 1  # warm-up and timed chunks of both modes, one diagnostic
    dense_flops = chunk_flops(cfg, num_steps=sampler.num_steps, batch=args.batch)["total"]
    if device.type == "cpu" and runs * dense_flops > 2e13:
        print(f"note: {cfg.name} makes {runs} chunks of up to {dense_flops / 1e12:.1f} TFLOP each; on a CPU "
              "(tens of GFLOP/s) that can take hours. --scaled runs the same layout at a CPU's size; "
              "--chunks 1 --warmup 0 runs the fewest chunks.", file=sys.stderr)
    model = build_model(cfg, seed=args.seed, device=device, dtype=dtype)
    with _settings_named_by_flags():
        policy = enable(model, sparse, sampler=sampler)  # validates the settings before any compute

    chunks = []
    for i in range(args.chunks):
        g = torch.Generator().manual_seed(args.seed * 100003 + i + 1)
        chunks.append((example_inputs(cfg, args.batch, generator=g, device=device),
                       policy.engine.initial_noise(args.batch, g)))
    mode = {"on": "bar", "off": "off"}.get(args.progress, "bar" if sys.stderr.isatty() else "lines")
    bar = Progress(runs, mode, label=f"demo {cfg.name}")
    for _ in range(args.warmup):
        policy.sample_dense(chunks[0][0], noise=chunks[0][1])
        bar.step("warm-up")
        policy.sample(chunks[0][0], noise=chunks[0][1])
        bar.step("warm-up")
    dense_ms, sparse_ms, act_err, lat_err, first_sparse = [], [], [], [], None
    for inputs, noise in chunks:
        dense, t_dense = timed(lambda: policy.sample_dense(inputs, noise=noise), device)
        bar.step("dense")
        sparse_out, t_sparse = timed(lambda: policy.sample(inputs, noise=noise), device)
        bar.step("sparse")
        dense_ms.append(t_dense)
        sparse_ms.append(t_sparse)
        act_err.append(_rel_err(sparse_out.actions, dense.actions))
        lat_err.append(_rel_err(sparse_out.future_latents, dense.future_latents))
        first_sparse = first_sparse or sparse_out
    diagnostic = policy.profile_steps(chunks[0][0], noise=chunks[0][1])
    bar.step("diagnostic")
    bar.close()

    k_layers = sparse.informative_layers
    kept, ns = sparse.kept_per_frame, cfg.tokens_per_frame
    flops_sparse = chunk_flops(cfg, kept_per_frame=kept, full_steps=sparse.full_steps,
                               num_steps=sampler.num_steps, batch=args.batch)["total"]
    med_dense, med_sparse = statistics.median(dense_ms), statistics.median(sparse_ms)
    results = {
        "preset": cfg.name, "device": str(device), "dtype": args.dtype, "batch": args.batch,
        "chunks": args.chunks, "warmup": args.warmup, "seed": args.seed,
        "num_steps": sampler.num_steps, "guidance_scale": sampler.guidance_scale,
        "full_steps": list(sparse.full_steps), "backend": policy.engine.backend,
        "sparse_steps": sum(not policy.engine.schedule.is_full(k) for k in range(sampler.num_steps)),
        "core": sparse.core, "anchors": sparse.anchors, "informative_layers": k_layers,
        "tokens_per_frame": kept, "tokens_per_frame_dense": ns,
        "pruning_ratio": 1.0 - kept / ns,
        "sequence_length_dense": policy.layout.total, "sequence_length_sparse": policy.packed_layout.total,
        "queries_per_step_dense": policy.layout.query_total, "queries_per_step_sparse": policy.packed_layout.query_total,
        "layout_dense": policy.layout.describe(), "layout_sparse": policy.packed_layout.describe(),
        "dense_ms": med_dense, "sparse_ms": med_sparse, "speedup": med_dense / med_sparse,
        "dense_ms_all": dense_ms, "sparse_ms_all": sparse_ms,
        "flops_dense": dense_flops, "flops_sparse": flops_sparse, "flops_pct": 100.0 * flops_sparse / dense_flops,
        "action_rel_err": statistics.mean(act_err), "latent_rel_err": statistics.mean(lat_err),
        "cross_step_overlap": cross_step_overlap(diagnostic.step_scores, k_layers),
        "cross_frame_overlap": cross_frame_overlap(diagnostic.step_scores, k_layers),
    }
    print(format_table(results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in results.items()},
                      f, indent=2)
    if args.heatmap:
        # The profile run's first step is the first sparse chunk's full step (same
        # inputs and noise); its scores are there whatever SparseConfig.keep_scores says.
        maps = core_score_maps(diagnostic.step_scores[0], k_layers)[0]
        write_png(args.heatmap, render_selection_heatmap(maps, first_sparse.selection[0], policy.layout.frame_grid))
    return results


def format_table(r: dict) -> str:
    """The demo's table as text."""
    def num(v, fmt):
        return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else format(v, fmt)
    packed = r.get("sparse_steps", 1) > 0  # with every step full, nothing ran packed

    def sparse_only(text):
        return text if packed else "n/a (no sparse step)"
    rows = [
        ("median latency per chunk (ms)", num(r["dense_ms"], ".2f"), num(r["sparse_ms"], ".2f")),
        ("speedup", "1.00x", num(r["speedup"], ".2f") + "x"),
        ("FLOPs per chunk (GFLOP)", num(r["flops_dense"] / 1e9, ".3f"), num(r["flops_sparse"] / 1e9, ".3f")),
        ("FLOPs (% of dense)", "100.0 %", num(r["flops_pct"], ".1f") + " %"),
        ("tokens kept per frame", str(r["tokens_per_frame_dense"]),
         sparse_only(f"{r['tokens_per_frame']} ({r['core']} core + {r['anchors']} anchors)")),
        ("sequence length (tokens)", str(r["sequence_length_dense"]), sparse_only(str(r["sequence_length_sparse"]))),
        ("queries per step (tokens)", str(r["queries_per_step_dense"]),
         sparse_only(str(r["queries_per_step_sparse"]))),
        ("action chunk rel. error vs dense", "", num(r["action_rel_err"], ".2e")),
        ("future latents rel. error vs dense", "", num(r["latent_rel_err"], ".2e")),
        ("cross-step attention overlap", num(r["cross_step_overlap"], ".3f"), ""),
        ("cross-frame attention overlap", num(r["cross_frame_overlap"], ".3f"), ""),
    ]
    head = (f"Sparse-WAM demo | preset {r['preset']} | {r['device']} {r['dtype']} | batch {r['batch']} | "
            f"{r['num_steps']} steps, guidance {r['guidance_scale']:g}, full steps {r['full_steps']} | "
            f"{r['backend']} | {r['chunks']} timed chunks (+{r['warmup']} warm-up)")
    w0 = max(len(a) for a, _, _ in rows)
    w1 = max(10, max(len(b) for _, b, _ in rows))
    w2 = max(10, max(len(c) for _, _, c in rows))
    lines = [head, f"layout {r['layout_dense']}  ->  packed {r['layout_sparse']}", "",
             f"{'':{w0}}  {'dense':>{w1}}  {'sparse':>{w2}}", f"{'-' * w0}  {'-' * w1}  {'-' * w2}"]
    lines += [f"{a:{w0}}  {b:>{w1}}  {c:>{w2}}" for a, b, c in rows]
    return "\n".join(lines)


def main(argv=None) -> int:
    """Entry point; returns the exit code: 0, 2 for invalid settings, 1 for a
    run that failed (out of memory, a file that could not be written, ...),
    with the reason on stderr."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.handler(args)
    except (ValueError, TypeError, RuntimeError, OSError, MemoryError) as err:
        if os.environ.get("SPARSE_WAM_RT_DEBUG"):
            raise  # the traceback, for an error that is not about the arguments
        if isinstance(err, (ValueError, TypeError)):  # the settings: our own messages, whole
            print(f"error: {err}\n(SPARSE_WAM_RT_DEBUG=1 shows where it was raised)", file=sys.stderr)
            return 2
        # A run that failed: torch's messages run to many lines; the first says what.
        text = str(err).strip()
        print(f"error ({type(err).__name__}): {text.splitlines()[0] if text else 'no message'}\n"
              "(SPARSE_WAM_RT_DEBUG=1 shows the whole message and where it was raised)", file=sys.stderr)
        return 1
    return 0
