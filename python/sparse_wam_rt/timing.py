"""Wall-clock timing shared by the demo and the benchmarks.

On a GPU every measurement is bracketed by CUDA events and synchronised at
both ends (ALGORITHM.md section 5); on the CPU it is ``time.perf_counter``.
"""

from __future__ import annotations

import statistics
import time
from typing import Callable

import torch

from .fields import int_arg

__all__ = ["timed", "median_ms"]


def _timing_device(device) -> torch.device:
    device = torch.device(device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise RuntimeError(f"timed: device {device} was asked for, but this torch sees no CUDA device")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"timed: device {device} does not exist ({torch.cuda.device_count()} CUDA devices)")
    elif device.type != "cpu":
        raise ValueError(f"timed: device must be 'cpu' or 'cuda[:N]', got {device}")
    return device


def timed(fn: Callable, device: torch.device):
    """``(result, milliseconds)`` of one call of ``fn``, synchronised at both ends.

    On ``cuda[:N]`` the events are recorded on that device's current stream
    (whichever device is current), so they bracket the work ``fn`` queues
    there; on ``cpu`` it is ``time.perf_counter``.
    """
    device = _timing_device(device)
    if device.type == "cuda":
        with torch.cuda.device(device):  # events and their stream on `device`, not on the current one
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            torch.cuda.synchronize()
            start.record()
            out = fn()
            end.record()
            torch.cuda.synchronize()
            return out, start.elapsed_time(end)
    t0 = time.perf_counter()
    out = fn()
    return out, (time.perf_counter() - t0) * 1e3


def median_ms(fn: Callable, device: torch.device, *, warmup: int, runs: int, progress=None) -> tuple[float, list]:
    """Median milliseconds of ``runs`` (>= 1) timed calls after ``warmup`` (>= 0) untimed ones.

    ``progress``, if given, is called once per call (warm-up and timed).
    Returns ``(median, all timed samples)``; for an even ``runs`` the median
    is the mean of the two middle samples.
    """
    warmup, runs = int_arg("warmup", warmup, 0), int_arg("runs", runs, 1)
    device = _timing_device(device)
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
