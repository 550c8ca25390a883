"""Every random stream derives from the experiment seed and a purpose.

``derive_seed(7, "scene", 12)`` is stable across processes and Python versions (it is a
hash, not ``hash()``), so the same config and seed give the same data, masks and
selections bit for bit. Library code never touches global random state: it takes a
generator made here.
"""

from __future__ import annotations

import hashlib

import numpy as np


def derive_seed(seed: int, *purpose: str | int) -> int:
    """A 63-bit seed from ``seed`` and a purpose path such as ``("scene", "urban", 3)``."""
    text = "/".join([str(int(seed)), *map(str, purpose)])
    digest = hashlib.blake2b(text.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


def numpy_rng(seed: int, *purpose: str | int) -> np.random.Generator:
    """A numpy generator for one purpose."""
    return np.random.default_rng(derive_seed(seed, *purpose))


def torch_generator(seed: int, *purpose: str | int, device: str = "cpu"):
    """A torch generator for one purpose (imported lazily: the simulator needs no torch)."""
    import torch

    gen = torch.Generator(device=device)
    gen.manual_seed(derive_seed(seed, *purpose))
    return gen
