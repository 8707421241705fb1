"""Wall-clock timing shared by the demo and the benchmarks.

On a GPU every measurement is bracketed by CUDA events and synchronised at
both ends (ALGORITHM.md section 5); on the CPU it is ``time.perf_counter``.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

import torch

__all__ = ["timed", "median_ms"]


def timed(fn: Callable, device: torch.device):
    """``(result, milliseconds)`` of one call of ``fn``, synchronised at both ends."""
    device = torch.device(device)
    if device.type == "cuda":
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        torch.cuda.synchronize(device)
        start.record()
        out = fn()
        end.record()
        torch.cuda.synchronize(device)
        return out, start.elapsed_time(end)
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def median_ms(fn: Callable, device: torch.device, *, warmup: int, runs: int, progress=None) -> tuple[float, list]:
    """Median milliseconds of ``runs`` timed calls after ``warmup`` untimed ones.

    ``progress``, if given, is called once per call (warm-up and timed).
    Returns ``(median, all timed samples)``.
    """
    for _ in range(warmup):
        fn()
        if progress:
            progress()
    samples = []
    for _ in range(runs):
        samples.append(timed(fn, device)[1])
        if progress:
            progress()
    return statistics.median(samples), samples
