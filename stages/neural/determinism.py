"""Same inputs, same bytes: torch's deterministic kernels, a fixed thread count and a seed.

On the CPU, the backward pass of an indexing gather with repeated indices (``x[index]``, as
the renderer gathers a ray's origin for each of its samples) adds the gradients up with
atomic adds across threads when the tensor is large, so their order, and the float sum,
change from run to run. ``torch.use_deterministic_algorithms`` makes that scatter serial.
The number of threads decides how some kernels (and ``grid_lookup``) split their work, so it
is fixed too: the version key holds it, and the same key gives the same bytes.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Iterator


@contextmanager
def deterministic_torch(threads: int, seed: int) -> Iterator[None]:
    """Within the block: deterministic kernels, ``threads`` intra-op CPU threads (0 = leave
    torch's default), and the global RNG seeded with ``seed``; the previous settings come back
    afterwards."""
    import torch

    was_deterministic = torch.are_deterministic_algorithms_enabled()
    was_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    was_threads = torch.get_num_threads()
    torch.use_deterministic_algorithms(True)
    if threads > 0:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(was_deterministic, warn_only=was_warn_only)
        torch.set_num_threads(was_threads)
