"""The default's training step against the same step with the cell MLP and RoPE as they were before bb9e1a2.

Two changes made the step cheaper without changing the model (tests pin both to the old formulas):
  - ``FineGrid``: the first layer's token columns run on the 4x4 tokens before the bilinear upsampling
    to the 8x8 cells, not on the upsampled cells (bilinear weights sum to one, so the two are equal);
  - ``apply_rope``: rotate-half as one flip with the sign folded into RoPE2D's sin (4 ops, not 10).
Both variants are built from params.yaml with the same weights, train on the same batches (random
pairs in the loader's contract, with surface points) and alternate over rounds in one process, so
load from other processes hits them alike; the before variant is the baseline of the ratio.

    python bench/cheaper_step.py [--out metrics/bench_cheaper_step.json] [--threads 2] [--rounds 8]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
import types
from pathlib import Path

import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import sacpose.attention as attention  # noqa: E402
import sacpose.rope as rope  # noqa: E402
from bench.model import PARAMS, make_batch  # noqa: E402
from pipeline.params import load_params  # noqa: E402
from sacpose import SACPose  # noqa: E402
from sacpose.correspondence import positional_encoding  # noqa: E402
from sacpose.training import make_optimizer  # noqa: E402

BASELINE = "before"


def rope_before(x: torch.Tensor, cos_sin: rope.Rope) -> torch.Tensor:
    """apply_rope before: chunk, negate and concatenate per axis half (takes the unsigned sin)."""
    cos, sin = cos_sin

    def rotate_half(t: torch.Tensor) -> torch.Tensor:
        t1, t2 = t.chunk(2, dim=-1)
        return torch.cat((-t2, t1), dim=-1)

    y_half, x_half = x.chunk(2, dim=-1)
    return x * cos + torch.cat((rotate_half(y_half), rotate_half(x_half)), dim=-1) * sin


def rope_tables_before(self: rope.RoPE2D, pos: torch.Tensor) -> rope.Rope:
    angles = torch.cat([pos[..., None].float() * self.inv_freq] * 2, dim=-1).flatten(-2)  # (..., N, head_dim)
    return angles.cos().unsqueeze(-3), angles.sin().unsqueeze(-3)


def cells_before(fine, stem_map: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
    """FineGrid before: the MLP on [stem, upsampled tokens, position code] of every cell."""
    B, N, C = tokens.shape
    coarse = tokens.transpose(1, 2).reshape(B, C, fine.grid, fine.grid)
    up = F.interpolate(coarse, size=fine.cells, mode="bilinear", align_corners=False)  # (B, C, g, g)
    parts = [stem_map.flatten(2).transpose(1, 2), up.flatten(2).transpose(1, 2)]
    if fine.position:
        parts.append(positional_encoding(2.0 * fine.uv - 1.0, fine.pe_freqs).expand(B, -1, -1))
    return fine.norm(fine.mlp(torch.cat(parts, dim=-1)))  # (B, M, C)


class Variant:
    def __init__(self, name: str, params, batches: list[dict]):
        torch.manual_seed(0)
        self.name, self.batches = name, batches
        self.model = SACPose(params.model, params.loss)
        self.optimizer = make_optimizer(self.model, params.train)
        if name == "before":
            self.model.fine.local = lambda stem_map: stem_map  # forward gets the stem map itself
            self.model.fine.forward = types.MethodType(cells_before, self.model.fine)
        self.step_s: list[float] = []

    def use(self) -> None:
        """The module-level RoPE functions are shared by every model: set this variant's."""
        before = self.name == "before"
        attention.apply_rope = rope_before if before else rope.apply_rope
        rope.RoPE2D.forward = rope_tables_before if before else CURRENT_ROPE_TABLES

    def step(self, batch: dict) -> float:
        losses = self.model.compute_losses(batch)
        self.optimizer.zero_grad(set_to_none=True)
        losses["loss"].backward()
        self.optimizer.step()
        return float(losses["loss"].detach())

    def time_round(self) -> None:
        self.use()
        start = time.perf_counter()
        for batch in self.batches:
            self.step(batch)
        self.step_s.append((time.perf_counter() - start) / len(self.batches))


CURRENT_ROPE_TABLES = rope.RoPE2D.forward


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="metrics/bench_cheaper_step.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=8, help="training steps per variant per round")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    params = load_params(PARAMS)
    batch_size, grid = params.train.batch_size, params.model.points_grid
    batches = [make_batch(batch_size, params.model.image_size, grid) for _ in range(args.steps)]
    variants = {name: Variant(name, params, batches) for name in ("before", "after")}
    first = {}
    for v in variants.values():  # warm-up, and the same loss from the same weights and batch
        v.use()
        first[v.name] = v.step(batches[0])
    for r in range(args.rounds):
        for v in variants.values():
            v.time_round()
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    median = {n: statistics.median(v.step_s) for n, v in variants.items()}
    result = {"baseline": BASELINE, "threads": args.threads, "batch_size": batch_size, "rounds": args.rounds,
              "steps_per_round": args.steps, "first_step_loss": first, "load_avg_1min_at_end": os.getloadavg()[0],
              "train_step_s_median": median, "train_step_s_min": {n: min(v.step_s) for n, v in variants.items()},
              "ratio_after_to_before": median["after"] / median[BASELINE]}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"step {median['after'] * 1e3:.1f} ms against {median[BASELINE] * 1e3:.1f} ms before "
          f"({result['ratio_after_to_before']:.3f}x, median of {args.rounds} rounds); first-step loss {first}")


if __name__ == "__main__":
    main()
