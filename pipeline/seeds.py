"""Moved from pipeline.meshsets.procedural."""
from __future__ import annotations

import hashlib

import numpy as np


def stable_int(text: str) -> int:
    """A process-independent 64-bit integer for ``text`` (Python's hash() is salted)."""
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little")


def object_rng(seed: int, object_id: str) -> np.random.Generator:
    """The generator for one object: its draws do not depend on any other object."""
    return np.random.default_rng([seed, stable_int(object_id)])
