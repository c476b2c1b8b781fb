"""One place where a run's ``seed`` becomes the seeds of its random streams.

Every random draw of a run is a pure function of ``(seed, stream, *index)``: the model's initial
weights (``"init"``), each training step's dropout (``"step", step``), the collector's scenarios.
A stream never depends on what ran before it, so an interrupted run resumed at step ``k`` draws
exactly what the uninterrupted run drew at step ``k``, and a run in a worker process draws what the
same run draws serially.

Library code never seeds the global RNG for its caller: :func:`rng_scope` forks torch's global RNG
(CPU and, for a CUDA device, that device), seeds it for the block and restores it afterwards.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections.abc import Iterator

import torch

_SEED_SPACE = 2**63 - 1


def derive_seed(seed: int, stream: str, *index: int) -> int:
    """A 63-bit seed for ``stream`` (and its ``index``, e.g. a step) of the run seeded by ``seed``.

    Stable across processes, platforms and Python versions (a hash of the decimal text, not
    Python's salted ``hash``); distinct streams are independent for practical purposes.
    """
    text = ":".join([str(int(seed)), stream, *(str(int(i)) for i in index)])
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") % _SEED_SPACE


@contextlib.contextmanager
def rng_scope(seed: int, device: str | torch.device = "cpu") -> Iterator[None]:
    """Run the block with torch's global RNG seeded by ``seed``; restore the caller's state after.

    Covers the CPU generator and, when ``device`` is a CUDA device, its generator: what draws from
    the default generators inside (``nn.Module`` initialisation, ``nn.Dropout``, ``torch.randn``
    without a generator) is then a function of ``seed`` alone.
    """
    device = torch.device(device)
    devices = [device] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices, device_type="cuda"):
        torch.manual_seed(int(seed))
        yield


__all__ = ["derive_seed", "rng_scope"]
