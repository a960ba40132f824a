"""Cost of the SAC-Pose model: parameters, MACs per pair, CPU inference latency and train step time.

Variants: the `default` and `croco_vitb` presets, each also with the ablations keypoints=dense,
regression=dense and regression=global; params.yaml's model, also with its training step compiled
(train.compile; the first step, which compiles, is reported apart). The default preset, measured in the same run, is the
baseline of every ratio. MACs are counted with torch.utils.flop_counter.FlopCounterMode
(MACs = FLOPs / 2; matmuls, convolutions and attention) for
  - inference: predict_rotation on one pair (both images encoded, query side regressed, no decoder),
  - train forward: the symmetric forward with reconstructions that compute_losses runs.
The paper reports 50.05 GMACs for its CroCo ViT-B model at N_kpt = 48 (48.52 / 49.28 / 50.82 at
16 / 32 / 64); `croco_vitb_gmacs_by_n_kpt` gives ours.

    python -m bench.model [--out metrics/bench_model.json] [--threads 2] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from dataclasses import asdict
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

from dataclasses import replace

from pipeline.params import load_params
from sacpose import LossConfig, SACPose, model_preset, random_rotations
from sacpose.training import LossModule

ABLATIONS = {"": {}, "+keypoints=dense": dict(keypoints="dense"),
             "+regression=dense": dict(regression="dense"), "+regression=global": dict(regression="global")}
PAPER_GMACS = {16: 48.52, 32: 49.28, 48: 50.05, 64: 50.82}
BASELINE = "default"
PARAMS = Path(__file__).resolve().parents[1] / "params.yaml"


def make_batch(B: int, S: int, grid: int = 0) -> dict[str, torch.Tensor]:
    """Random pairs in the loader's contract; with ``grid``, per-patch surface points for L_geo too."""
    g = torch.Generator().manual_seed(0)
    batch = {"query": torch.rand(B, 3, S, S, generator=g), "ref": torch.rand(B, 3, S, S, generator=g),
             "query_mask": (torch.rand(B, 1, S, S, generator=g) > 0.5).float(),
             "ref_mask": (torch.rand(B, 1, S, S, generator=g) > 0.5).float(), "dR": random_rotations(B, g)}
    for side in ("query", "ref") if grid else ():
        batch[f"{side}_points"] = torch.rand(B, grid * grid, 3, generator=g) - 0.5
        batch[f"{side}_points_weight"] = (torch.rand(B, grid * grid, generator=g) > 0.4).float()
    return batch


def count_macs(fn) -> float:
    with FlopCounterMode(display=False) as counter:
        fn()
    return counter.get_total_flops() / 2


class Subject:
    """One variant under measurement: its model, a one-pair input and a training batch."""

    def __init__(self, preset: str, overrides: dict, train_batch: int, infer_calls: int, train_calls: int,
                 model: SACPose | None = None, fused: bool = True, compiled: bool = False):
        self.preset, self.overrides, self.train_batch, self.fused = preset, overrides, train_batch, fused
        self.infer_calls, self.train_calls = infer_calls, train_calls
        if model is None:  # a regression ablation has no points for the depth-supervised losses
            cfg = model_preset(preset, **overrides)
            supervised = cfg.regression == "correspondence" and cfg.points != "ray"
            model = SACPose(cfg, LossConfig() if supervised else LossConfig(geometry_weight=0.0, match_weight=0.0))
        self.model = model
        S = self.model.cfg.image_size
        grid = self.model.cfg.points_grid if self.model.needs_surface_points else 0
        self.one, self.batch = make_batch(1, S), make_batch(train_batch, S, grid)
        self.latency_s: list[float] = []
        self.step_s: list[float] = []
        # train.compile: the step through torch.compile as sacpose.training.compile_step builds it
        self.losses = torch.compile(LossModule(self.model), dynamic=False) if compiled else self.model.compute_losses
        self.compile_s: float | None = None if not compiled else 0.0

    def one_inputs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The one-pair input as the network reads it (RGB, and the mask under model.mask_input)."""
        return (self.model.inputs(self.one["query"], self.one["query_mask"]),
                self.model.inputs(self.one["ref"], self.one["ref_mask"]))

    def infer(self) -> None:
        self.model.eval()
        self.model.predict_rotation(*self.one_inputs())

    def train_step(self, opt: torch.optim.Optimizer) -> None:
        self.model.train()
        losses = self.losses(self.batch)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()

    def time_round(self) -> None:
        """A few timed calls of each; a fresh AdamW per round (its state is freed afterwards): fused as
        sacpose.training.make_optimizer builds it, or the per-tensor foreach step of earlier defaults."""
        self.infer()  # warm-up
        for _ in range(self.infer_calls):
            self.latency_s.append(timed(self.infer))
        opt = torch.optim.AdamW(self.model.parameters(), lr=1e-6, **({"fused": True} if self.fused else {"foreach": True}))
        warm_up = timed(lambda: self.train_step(opt))  # allocates the optimizer state (and compiles, once)
        if self.compile_s == 0.0:
            self.compile_s = warm_up
        for _ in range(self.train_calls):
            self.step_s.append(timed(lambda: self.train_step(opt)))
        self.model.zero_grad(set_to_none=True)

    def static(self) -> dict[str, float]:
        self.model.eval()
        macs_inf = count_macs(lambda: self.model.predict_rotation(*self.one_inputs()))
        with torch.no_grad():
            macs_train = count_macs(lambda: self.model(*self.one_inputs(), symmetric=True))
        return {"params_M": sum(p.numel() for p in self.model.parameters()) / 1e6,
                "gmacs_inference_per_pair": macs_inf / 1e9, "gmacs_train_forward_per_pair": macs_train / 1e9}

    def summary(self) -> dict[str, float]:
        step = min(self.step_s)
        return {"preset": self.preset, "overrides": self.overrides, **self.static(),
                "cpu_latency_ms_per_pair": 1e3 * min(self.latency_s),
                "cpu_latency_ms_per_pair_median": 1e3 * statistics.median(self.latency_s),
                "train_batch": self.train_batch, "train_step_s": step,
                "train_step_s_median": statistics.median(self.step_s), "train_pairs_per_s": self.train_batch / step,
                "timed_calls": {"inference": len(self.latency_s), "train_step": len(self.step_s)},
                **({} if self.compile_s is None else {"first_step_s_with_compile": self.compile_s})}


def timed(fn) -> float:
    t = time.perf_counter()
    fn()
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="metrics/bench_model.json")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--smoke", action="store_true", help="the default preset and params.yaml only, one call each (tests)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    # preset -> (train batch, inference calls per round, train steps per round)
    plans = {"default": (2, 1, 1)} if args.smoke else {"default": (8, 10, 4), "croco_vitb": (2, 2, 1)}
    subjects = {preset + suffix: Subject(preset, kw, *plan)
                for preset, plan in plans.items() for suffix, kw in ABLATIONS.items() if not (args.smoke and kw)}
    # What `make repro` trains (params.yaml); the previous CPU default (one answer per pair instead of
    # the four of test_time_views=mirror_swap, and the per-tensor AdamW step); the one before (matches between the 4x4 tokens, L_rec
    # and its decoder on); and that one with the paper's ray points, without the depth-supervised
    # losses (the default before those).
    params = load_params(PARAMS)
    previous_model, previous_loss = (replace(params.model, match_grid=0, svd_centre=False),
                                     replace(params.loss, rec_weight=1.0, match_weight=5.0))
    subjects["params.yaml"] = Subject("params.yaml", {}, *plans["default"], model=SACPose(params.model, params.loss))
    if not args.smoke:
        subjects["params.yaml+compile"] = Subject("params.yaml", {"train.compile": "always"}, *plans["default"],
                                                  model=SACPose(params.model, params.loss), compiled=True)
    subjects["previous default"] = Subject(
        "params.yaml", {"test_time_views": "given"}, *plans["default"],
        model=SACPose(replace(params.model, test_time_views="given"), params.loss), fused=False)
    subjects["token matches"] = Subject(
        "params.yaml", {"match_grid": 0}, *plans["default"], model=SACPose(previous_model, previous_loss))
    subjects["params.yaml+points=ray"] = Subject(
        "params.yaml", {"points": "ray", "match_grid": 0}, *plans["default"],
        model=SACPose(replace(previous_model, points="ray"), replace(previous_loss, geometry_weight=0.0, match_weight=0.0)))
    for r in range(args.rounds):  # interleaved, so load from other processes hits every variant alike
        for name, subject in subjects.items():
            subject.time_round()
        print(f"round {r + 1}/{args.rounds} done, load {os.getloadavg()[0]:.2f}", flush=True)
    variants = {name: subject.summary() for name, subject in subjects.items()}
    del subjects
    base = variants[BASELINE]
    for v in variants.values():
        v["ratio_to_default"] = {k: v[k] / base[k] for k in
                                 ("params_M", "gmacs_inference_per_pair", "cpu_latency_ms_per_pair", "train_step_s")}
    by_kpt = {}
    for n in () if args.smoke else PAPER_GMACS:
        model = SACPose(model_preset("croco_vitb", n_kpt=n), LossConfig(geometry_weight=0.0, match_weight=0.0)).eval()
        one = make_batch(1, 224)
        by_kpt[n] = count_macs(lambda: model.predict_rotation(one["query"], one["ref"])) / 1e9
    result = {
        "baseline": BASELINE, "device": "cpu", "cpu": platform.processor() or platform.machine(),
        "torch": torch.__version__, "threads": torch.get_num_threads(), "load_avg_1min_at_end": os.getloadavg()[0],
        "timing": "wall time, minimum over all timed calls (median beside it), variants interleaved over "
                  "rounds on a shared CPU; latency = predict_rotation on one pair; "
                  "train step = compute_losses + backward + AdamW step on train_batch pairs",
        "configs": {p: asdict(model_preset(p)) for p in plans},
        "variants": variants,
        "croco_vitb_gmacs_by_n_kpt": by_kpt, "paper_gmacs_by_n_kpt": PAPER_GMACS,
    }

    print("\n| variant | params (M) | GMACs/pair inf | GMACs/pair train fwd | CPU latency ms/pair "
          "| train step s (batch) | pairs/s | latency x default |\n|---|---|---|---|---|---|---|---|")
    for name, v in variants.items():
        print(f"| {name} | {v['params_M']:.2f} | {v['gmacs_inference_per_pair']:.3f} | "
              f"{v['gmacs_train_forward_per_pair']:.3f} | {v['cpu_latency_ms_per_pair']:.1f} | "
              f"{v['train_step_s']:.3f} ({v['train_batch']}) | {v['train_pairs_per_s']:.1f} | "
              f"{v['ratio_to_default']['cpu_latency_ms_per_pair']:.1f} |")
    if args.smoke:
        return write_result(result, args.out)
    plain, compiled = variants["params.yaml"], variants["params.yaml+compile"]
    result["compile_step_ratio_to_params_yaml"] = compiled["train_step_s"] / plain["train_step_s"]
    print(f"train.compile: a step {result['compile_step_ratio_to_params_yaml']:.2f}x params.yaml's eager one "
          f"(median {compiled['train_step_s_median'] / plain['train_step_s_median']:.2f}x), "
          f"first step {compiled['first_step_s_with_compile']:.0f} s")
    print("croco_vitb GMACs by n_kpt (ours vs paper):",
          {n: (round(by_kpt[n], 2), PAPER_GMACS[n]) for n in PAPER_GMACS})
    write_result(result, args.out)


def write_result(result: dict, out: str) -> None:
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    Path(out).write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
