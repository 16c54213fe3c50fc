"""A stage is a pure function of its inputs: the same version key gives the same bytes, alone
and beside busy processes."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys

import pytest
import torch

from conftest import REPO
from stages.neural.determinism import deterministic_torch


def _gather_gradient_digest() -> str:
    """The gradient of a gather with many repeated indices (the renderer's per-sample gather of
    its ray's origin), large enough for torch's CPU kernel to add it up over threads."""
    g = torch.Generator().manual_seed(0)
    source = torch.randn(64, 3, generator=g, requires_grad=True)
    index = torch.randint(0, 64, (200_000,), generator=g)
    weights = torch.randn(200_000, 3, generator=g)
    (source[index] * weights).sum().backward()
    return hashlib.sha256(source.grad.numpy().tobytes()).hexdigest()


def test_a_gather_with_repeated_indices_adds_up_in_one_order():
    with deterministic_torch(threads=2, seed=0):
        digests = {_gather_gradient_digest() for _ in range(20)}
    assert len(digests) == 1


def test_the_settings_come_back_after_the_block():
    before = (torch.are_deterministic_algorithms_enabled(), torch.get_num_threads())
    with deterministic_torch(threads=1, seed=3):
        assert torch.are_deterministic_algorithms_enabled()
        assert torch.get_num_threads() == 1
        first = torch.rand(3)
    with deterministic_torch(threads=1, seed=3):
        assert torch.equal(torch.rand(3), first)
    assert (torch.are_deterministic_algorithms_enabled(), torch.get_num_threads()) == before


@pytest.mark.slow
@pytest.mark.timeout(2400)
def test_tiny_reconstruction_gives_the_same_bytes_alone_and_beside_two_busy_processes(tmp_path):
    """`bench/determinism.py` on the tiny config: `reconstruct` alone, then `--force` beside two
    busy-looping processes, writes the same checkpoints, poses and masks."""
    proc = subprocess.run(
        [sys.executable, "bench/determinism.py", "--runs", "1", "--busy", "2", "--store", str(tmp_path / "store"),
         "--out", str(tmp_path / "out"), "-c", "configs/tiny.yaml"],
        cwd=REPO, capture_output=True, text=True, timeout=2300,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((tmp_path / "out" / "determinism.json").read_text())
    assert result["identical"] and len(result["runs"]) == 2
    first, second = (r["outputs"] for r in result["runs"])
    assert {"checkpoints", "poses", "masks"} <= set(first)
    assert first == second
    assert result["runs"][0]["version"] != result["runs"][1]["version"]
