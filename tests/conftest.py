"""Shared fixtures: the devices every op test runs on, and a per-test generator."""

import zlib

import pytest
import torch

import sparse_wam_rt


def available_devices():
    devs = ["cpu"]
    if torch.cuda.is_available() and sparse_wam_rt.cuda_kernels_built():
        devs.append("cuda")
    return devs


@pytest.fixture(params=["cpu", "cuda"])
def device(request):
    """Each test runs on the CPU kernels and, where built and present, on CUDA."""
    if request.param not in available_devices():
        pytest.skip(f"no {request.param} kernels on this machine/build")
    return torch.device(request.param)


@pytest.fixture
def gen(request):
    """A CPU generator seeded from the test's own id: every test (and every
    parametrisation) draws different random inputs, reproducibly."""
    return torch.Generator().manual_seed(zlib.crc32(request.node.nodeid.encode()))
