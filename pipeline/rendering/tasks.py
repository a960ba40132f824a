"""What a rendering run passes around: one object's task and result, the run's summary and errors.

Shared by the render units, the run over an index, its executors and the Zero123 import, which
therefore import this small module rather than each other.
"""
from __future__ import annotations

import logging
import os
import socket
from collections import defaultdict
from dataclasses import dataclass, field

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ObjectTask:
    """One usable object of the mesh index and where its outputs go."""

    object_id: str
    category: str
    mesh_path: str
    transform: tuple[float, ...]
    mesh_sha256: str
    unit_key: str


@dataclass
class ObjectResult:
    object_id: str
    status: str  # "ok" | "rejected"
    reason: str = ""
    views: int = 0
    bytes: int = 0
    timings: dict[str, float] = field(default_factory=dict)
    worker: str = ""  # which process rendered it ("host:pid"), for logs and the retry test


class RenderError(RuntimeError):
    """The stage cannot render at all (no renderer, every worker failing to start, no cluster)."""


@dataclass
class RunSummary:
    rendered: int = 0
    rejected: int = 0
    skipped: int = 0
    views: int = 0
    bytes: int = 0
    seconds: float = 0.0
    startup: float = 0.0  # pool: until the slowest worker was ready; ray: connecting to (or starting) Ray
    workers: int = 0  # pool processes, or Ray task slots of the cluster
    timings: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    rejects: list[tuple[str, str]] = field(default_factory=list)
    executor: str = "pool"
    devices: dict[str, int] = field(default_factory=dict)  # worker device description -> workers using it

    @property
    def views_per_second(self) -> float:
        return self.views / self.seconds if self.seconds > 0 else 0.0

    def add(self, result: ObjectResult) -> None:
        """Count one finished object."""
        if result.status == "ok":
            self.rendered += 1
            self.views += result.views
            self.bytes += result.bytes
        else:
            self.rejected += 1
            self.rejects.append((result.object_id, result.reason))
            log.warning("rejected %s: %s", result.object_id, result.reason)
        for key, value in result.timings.items():
            self.timings[key] += value


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}"
