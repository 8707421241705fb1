"""One-off A/B timing of the CPU scoring kernel against the PyTorch reference
(2026-12-17, fifth session): the paper shapes and inputs of bench/kernels.py,
bf16, contiguous and (B, L, heads, d) strided q/k, median of 7 calls after one
warm-up. Run once per build: `.venv/bin/python bench/results/cpu_scores_ab_2026-12-17.py`."""
import sys
from pathlib import Path

import torch

import sparse_wam_rt as swr
from sparse_wam_rt import reference as ref
from sparse_wam_rt.timing import median_ms

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from kernels import PRESETS, scoring_inputs  # noqa: E402  (bench/kernels.py)

cpu = torch.device("cpu")
for name, c in PRESETS.items():
    for layout in ("contiguous", "strided"):
        args = scoring_inputs(c, cpu, layout=layout)
        ref_ms = median_ms(lambda: ref.action_future_scores(*args), cpu, warmup=1, runs=7)[0]
        kernel_ms = median_ms(lambda: swr.action_future_scores(*args), cpu, warmup=1, runs=7)[0]
        err = (swr.action_future_scores(*args) - ref.action_future_scores(*args)).abs().max().item()
        print(f"{name:8s} {layout:10s} ref {ref_ms:7.2f} ms  kernel {kernel_ms:7.2f} ms  "
              f"{ref_ms / kernel_ms:5.2f}x  maxerr {err:.2e}")
