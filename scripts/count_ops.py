#!/usr/bin/env python
"""How many PyTorch ops one action chunk dispatches, dense and sparse (runs on the CPU).

    python scripts/count_ops.py [--preset fastwam-joint] [--layers 30] [--top 12]

Builds a CPU-sized copy of the preset (``scaled_down``: the preset's layers,
token counts and structure, tiny hidden sizes) and counts every op that
reaches the dispatcher (views included) during one eager chunk, dense and
sparse, with the most frequent ops. On a GPU an eager step of the smaller
presets costs host time per op rather than FLOPs, so this count, not the CPU
wall time, predicts where eager time goes there. A diagnostic, not a benchmark.
"""

from __future__ import annotations

import argparse
import collections
import sys

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from sparse_wam_rt.models import build_model, example_inputs, get_preset, preset_names, scaled_down
from sparse_wam_rt.pilot import SparseConfig, enable


class OpCounter(TorchDispatchMode):
    """Counts the ops dispatched while active, by name."""

    def __init__(self):
        super().__init__()
        self.counts: collections.Counter = collections.Counter()

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        self.counts[func.overloadpacket.__name__] += 1
        return func(*args, **(kwargs or {}))


def count_chunk_ops(preset: str, layers: int | None = None) -> dict[str, collections.Counter]:
    """Op counts of one eager dense chunk and one eager sparse chunk of ``preset``'s CPU-sized copy."""
    cfg = scaled_down(preset, num_layers=get_preset(preset).num_layers if layers is None else layers,
                      grid_factor=1, hidden=32,
                      head_dim=8)
    policy = enable(build_model(cfg, seed=0).eval(), SparseConfig.for_preset(preset).replace(backend="eager"))
    inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(1))
    noise = policy.engine.initial_noise(1, torch.Generator().manual_seed(2))
    out = {}
    with torch.inference_mode():
        for mode in ("dense", "sparse"):
            with OpCounter() as counter:
                policy.engine.run_chunk(inputs, noise, mode=mode)
            out[mode] = counter.counts
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--preset", default="fastwam-joint", choices=preset_names())
    p.add_argument("--layers", type=int, default=None, help="layers (default: the preset's own)")
    p.add_argument("--top", type=int, default=12, help="most frequent ops to list")
    args = p.parse_args(argv)
    layers = get_preset(args.preset).num_layers if args.layers is None else args.layers
    if layers < 1:
        p.error(f"--layers must be >= 1, got {layers}")
    steps = get_preset(args.preset).num_steps
    for mode, counts in count_chunk_ops(args.preset, layers).items():
        total = sum(counts.values())
        print(f"{args.preset} ({layers} layers, {steps} steps) {mode} chunk: {total} ops, "
              f"{total / steps:.0f} per step")
        for name, n in counts.most_common(args.top):
            print(f"  {n:7d}  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
