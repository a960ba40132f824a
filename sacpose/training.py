"""The training loop: optimiser, schedule, logging, checkpoints, resume, DDP, NaN guard.

The loop is model-agnostic over batches in the loader contract (``query``, ``ref``,
``query_mask``, ``ref_mask``, ``dR``, ``pair_id``); the model supplies ``compute_losses``.
Resume is at epoch granularity: ``checkpoints/last.pt`` holds model, optimiser, schedule
and the epoch it finished, and epoch ``e``'s sample order and augmentations derive from
(seed, e) alone, so a resumed run replays exactly what an uninterrupted one would.
"""
from __future__ import annotations

import contextlib
import hashlib
import logging
import math
import os
import socket
import time
from pathlib import Path
from typing import Callable, Iterable

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from .config import TrainConfig
from .confidence import EVIDENCE
from .geometry import angular_error_deg
from .metrics import summarise_errors

log = logging.getLogger(__name__)

# train.compile=auto compiles runs of at least this many steps. On 2 CPU cores a compiled model
# step takes about 0.83x an eager one (bench/model.py), the loader's share of a step not at all,
# and a cold compile about 3 minutes: it pays back after roughly 6000 steps, so the default run
# (7110) gains nothing it could count on. With one thread a compiled step was no faster, nor was it in a
# whole run of the 8128-step default (0.30 against 0.29 s a step; docs/probes.md, twenty-fifth stop).
COMPILE_MIN_STEPS = 10_000


class NonFiniteLoss(RuntimeError):
    """Raised when a loss is NaN or infinite, with what is needed to reproduce it."""


# --- environment ---------------------------------------------------------------------------

def resolve_device(name: str) -> torch.device:
    """``auto``/``cuda``/``cpu`` -> a device; under torchrun a GPU process takes GPU ``LOCAL_RANK``
    of its node (``--nproc_per_node G`` puts G processes on G GPUs, not all on GPU 0)."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        raise RuntimeError("train.device: 'cuda' requested but torch.cuda.is_available() is False")
    if name == "cuda" and "LOCAL_RANK" in os.environ:
        device = torch.device("cuda", int(os.environ["LOCAL_RANK"]))
        torch.cuda.set_device(device)
        return device
    return torch.device(name)


def distributed_context() -> tuple[int, int]:
    """(rank, world_size); initialises the process group under torchrun."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def weights_digest(model: torch.nn.Module) -> str:
    """sha256 of every parameter and buffer, by name: equal digests mean bit-identical weights."""
    digest = hashlib.sha256()
    for name, tensor in sorted(model.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def check_replicas_identical(model: torch.nn.Module) -> str:
    """Under DDP, compare every rank's weights digest; raise when any rank differs. The digest."""
    digest = weights_digest(model)
    rank, world = distributed_context()
    if world == 1:
        return digest
    digests: list[str] = [""] * world
    dist.all_gather_object(digests, digest)
    log.info("rank %d of %d (%s): weights sha256 %s", rank, world, socket.gethostname(), digest)
    if len(set(digests)) != 1:
        raise RuntimeError("DDP replicas diverged: weights sha256 per rank " +
                           ", ".join(f"{r}: {d[:12]}" for r, d in enumerate(digests)))
    if rank == 0:
        log.info("weights identical on all %d ranks", world)
    return digest


def seed_everything(seed: int, deterministic: bool) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    if deterministic:
        # The eager half of torch.use_deterministic_algorithms: the public call also sets the
        # compiler's flag, importing torch._inductor (1.6 s of every training process's start);
        # compile_step sets that flag itself when it compiles.
        torch._C._set_deterministic_algorithms(True, warn_only=True)
        os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")


# --- optimisation --------------------------------------------------------------------------

def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Optimizer:
    # No weight decay on norms, biases and learned embeddings (1-D or explicitly positional).
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if param.requires_grad:
            (no_decay if param.ndim <= 1 or "embed" in name or "query" in name else decay).append(param)
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    # fused: one kernel over all parameters; on a 2-core CPU the per-tensor foreach step was 10 % of a
    # training step (15 ms of 159), fused takes a sixth of that (bench/model.py)
    if cfg.optimizer == "adam":
        return torch.optim.Adam(groups, lr=cfg.lr, fused=True)
    return torch.optim.AdamW(groups, lr=cfg.lr, fused=True)


def make_schedule(optimizer, cfg: TrainConfig, steps_per_epoch: int) -> torch.optim.lr_scheduler.LambdaLR:
    total = max(1, cfg.epochs * steps_per_epoch if not cfg.max_steps else min(cfg.max_steps, cfg.epochs * steps_per_epoch))

    def factor(step: int) -> float:
        warm = min(1.0, (step + 1) / cfg.warmup_steps) if cfg.warmup_steps else 1.0
        if cfg.schedule == "cosine":
            return warm * 0.5 * (1 + math.cos(math.pi * min(step, total) / total))
        if cfg.schedule == "step":
            return warm * cfg.step_gamma ** (step // (cfg.step_epochs * steps_per_epoch))
        return warm

    return torch.optim.lr_scheduler.LambdaLR(optimizer, factor)


# --- checkpoints ---------------------------------------------------------------------------

def save_checkpoint(path: Path, **state) -> None:
    """Atomic save: a kill mid-write leaves the previous checkpoint intact."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, fingerprint: str) -> dict | None:
    """The checkpoint at ``path`` if an unfinished run with the same ``fingerprint`` wrote it.

    A finished run's checkpoint is not resumed: rerunning a finished stage (``dvc repro
    --force``) trains again from scratch.
    """
    if not path.is_file():
        return None
    state = torch.load(path, map_location="cpu", weights_only=False)
    if state.get("fingerprint") != fingerprint:
        log.warning("ignoring %s: written by a run with other params or data", path)
        return None
    if state.get("finished"):
        log.info("ignoring %s: its run finished; training from scratch", path)
        return None
    return state


# --- the loop ------------------------------------------------------------------------------

def equal_steps(local_steps: int, world: int, device: torch.device) -> int:
    """Steps per epoch every rank can take: ranks' shares may differ by a sample, and a rank
    that steps alone would wait forever in DDP's all-reduce."""
    if world == 1:
        return local_steps
    steps = torch.tensor([local_steps], device=device)
    dist.all_reduce(steps, op=dist.ReduceOp.MIN)
    return int(steps.item())


def compile_step(net: torch.nn.Module, cfg: TrainConfig, total_steps: int) -> torch.nn.Module | None:
    """``torch.compile(net)`` when ``cfg.compile`` asks for it (always, or auto for a run of
    ``total_steps >= COMPILE_MIN_STEPS``), else None. Static shapes: a batch of another size
    (an epoch's last, partial one) should run ``net`` itself rather than compile again."""
    if cfg.compile == "never" or (cfg.compile == "auto" and total_steps < COMPILE_MIN_STEPS):
        return None
    log.info("compiling the training step (torch.compile, train.compile=%s): the first step takes about three "
             "minutes on 2 CPU cores, every later one 0.83x to 1.05x an eager one; train.compile=never runs it "
             "eagerly", cfg.compile)
    if torch.are_deterministic_algorithms_enabled():  # seed_everything set the eager flag only
        torch.use_deterministic_algorithms(True, warn_only=torch.is_deterministic_algorithms_warn_only_enabled())
    return torch.compile(net, dynamic=False)


class LossModule(torch.nn.Module):
    """``forward(batch) -> losses``: the unit DistributedDataParallel wraps."""

    def __init__(self, model: torch.nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        return self.model.compute_losses(batch)


def to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if torch.is_tensor(v) else v for k, v in batch.items()}


def check_finite(losses: dict[str, torch.Tensor], step: int, batch: dict) -> None:
    if torch.isfinite(losses["loss"]).item():
        return
    terms = {k: float(v.detach()) for k, v in losses.items()}
    ids = batch.get("pair_id")
    ids = ids.tolist() if torch.is_tensor(ids) else ids
    raise NonFiniteLoss(f"non-finite loss at step {step}: terms {terms}; batch pair_id {ids}")


def optimisation_step(net: torch.nn.Module, batch: dict, step: int, optimizer: torch.optim.Optimizer,
                      schedule: torch.optim.lr_scheduler.LRScheduler, cfg: TrainConfig,
                      compiled: torch.nn.Module | None = None, autocast=None) -> dict[str, torch.Tensor]:
    """One update of ``net`` (a :class:`LossModule`, maybe DDP-wrapped) on ``batch``: forward, NaN guard,
    backward, clip (``cfg.grad_clip``; 0 = off), optimiser and schedule. Returns the losses.

    ``train`` and ``scripts/probe.py`` both step through here, so a probe trains as the stage does.
    ``compiled`` runs only full batches: its shapes are static, and a partial batch would compile again.
    """
    forward = compiled if compiled is not None and len(batch["dR"]) == cfg.batch_size else net
    with autocast if autocast is not None else contextlib.nullcontext():
        losses = forward(batch)
    check_finite(losses, step, batch)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    if cfg.grad_clip:  # clip_grad_norm_ at max_norm 0 would zero every gradient
        torch.nn.utils.clip_grad_norm_(net.parameters(), cfg.grad_clip)
    optimizer.step()
    schedule.step()
    return losses


@torch.no_grad()
def rotation_errors(model: torch.nn.Module, loader: Iterable[dict], device: torch.device,
                    views: str | None = None) -> dict[str, np.ndarray]:
    """Per-pair predictions on ``loader``: errors (deg), gt angles (deg), dR_pred, confidence and the
    evidence of ``sacpose.confidence.EVIDENCE`` (NaN where the model reports none; ``views``: the
    test-time views, default the model's ``test_time_views``)."""
    module = model.module if hasattr(model, "module") else model
    was_training = module.training
    module.eval()
    parts: dict[str, list] = {"error_deg": [], "gt_angle_deg": [], "dR_pred": [], "confidence": [], "pair_id": [],
                              **{name: [] for name in EVIDENCE}}
    for batch in loader:
        batch = to_device(batch, device)
        out = module.estimate(module.inputs(batch["query"], batch["query_mask"]),
                              module.inputs(batch["ref"], batch["ref_mask"]), views)
        dR_gt = batch["dR"].to(out["dR"].dtype)
        eye = torch.eye(3, dtype=dR_gt.dtype, device=dR_gt.device).expand_as(dR_gt)
        parts["error_deg"].append(angular_error_deg(dR_gt, out["dR"]).cpu())
        parts["gt_angle_deg"].append(angular_error_deg(eye, dR_gt).cpu())
        parts["dR_pred"].append(out["dR"].cpu())
        conf = out.get("confidence")
        parts["confidence"].append(conf.cpu() if conf is not None else torch.full((len(dR_gt),), float("nan")))
        parts["pair_id"].append(torch.as_tensor(batch["pair_id"]).cpu())
        for name in EVIDENCE:  # what the calibrated confidence reads; NaN where the model has none
            found = out.get(name)
            parts[name].append(found.cpu() if found is not None else torch.full((len(dR_gt),), float("nan")))
    module.train(was_training)
    if not parts["error_deg"]:
        return {k: np.zeros((0,)) for k in parts}
    return {k: torch.cat(v).double().numpy() if k != "pair_id" else torch.cat(v).numpy() for k, v in parts.items()}


def train(model: torch.nn.Module, train_loader, cfg: TrainConfig, checkpoint: Path, fingerprint: str,
          val_loader=None, live=None, on_epoch: Callable[[int, dict], None] | None = None,
          train_eval_loader=None) -> torch.nn.Module:
    """Train ``model`` for ``cfg.epochs``; resumes from ``checkpoint`` when it matches ``fingerprint``.

    ``live`` is a dvclive.Live (rank 0 only) or None. After every epoch the model is scored on
    ``val_loader`` (logged as ``val/...``) and on ``train_eval_loader`` (a fixed subset of the
    training pairs without augmentation, ``train_eval/...``): the two curves side by side show
    whether the model fits at all and whether what it fits generalises. Returns the trained
    (unwrapped) model.
    """
    rank, world = distributed_context()
    device = resolve_device(cfg.device)
    model.to(device)
    net: torch.nn.Module = LossModule(model)
    if world > 1:  # DDP hooks forward(): route the whole loss through it so gradients all-reduce
        net = torch.nn.parallel.DistributedDataParallel(net, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = make_optimizer(model, cfg)
    steps_per_epoch = equal_steps(len(train_loader), world, device)
    schedule = make_schedule(optimizer, cfg, steps_per_epoch)
    start_epoch, step = 0, 0
    state = load_checkpoint(checkpoint, fingerprint)
    if state is not None:
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        start_epoch, step = state["epoch"] + 1, state["step"]
        log.info("resuming from %s after epoch %d (step %d)", checkpoint, state["epoch"], step)
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.amp and device.type == "cuda")
    total_steps = cfg.epochs * steps_per_epoch if not cfg.max_steps else min(cfg.max_steps, cfg.epochs * steps_per_epoch)
    bar = tqdm(total=total_steps, initial=step, desc="train", unit="step", disable=rank != 0 or None)
    compiled = compile_step(net, cfg, total_steps - step)
    for epoch in range(start_epoch, cfg.epochs):
        if cfg.max_steps and step >= cfg.max_steps:
            break
        for owner in (train_loader.dataset, getattr(train_loader, "sampler", None)):
            if hasattr(owner, "set_epoch"):
                owner.set_epoch(epoch)
        net.train()
        seen, tick = 0, time.perf_counter()
        for batch, _ in zip(train_loader, range(steps_per_epoch)):
            batch = to_device(batch, device)
            losses = optimisation_step(net, batch, step, optimizer, schedule, cfg, compiled, autocast)
            step += 1
            seen += len(batch["dR"])
            bar.update(1)
            if live is not None and step % cfg.log_every_steps == 0:
                elapsed = time.perf_counter() - tick
                for name, value in losses.items():
                    live.log_metric(f"train/{name}", float(value.detach()))
                live.log_metric("train/lr", optimizer.param_groups[0]["lr"])
                live.log_metric("train/pairs_per_s", seen * world / max(elapsed, 1e-9))
                live.next_step()
                bar.set_postfix(loss=f"{float(losses['loss'].detach()):.3f}", pairs_s=f"{seen * world / max(elapsed, 1e-9):.0f}")
            if cfg.max_steps and step >= cfg.max_steps:
                break
        summary = {}
        for name, loader in (("train_eval", train_eval_loader), ("val", val_loader)):
            if loader is None or rank != 0:
                continue
            # the pair as given: the curve tracks learning; evaluate scores the model's test-time views
            scores = summarise_errors(rotation_errors(model, loader, device, views="given")["error_deg"])
            if live is not None:
                for key in ("mae_deg", "acc15", "acc30"):
                    if scores[key] is not None:
                        live.log_metric(f"{name}/{key}", scores[key], plot=True)
            log.info("epoch %d (step %d): %s %s", epoch, step, name, scores)
            if name == "val":
                summary = scores
        if rank == 0:
            finished = epoch == cfg.epochs - 1 or bool(cfg.max_steps and step >= cfg.max_steps)
            save_checkpoint(checkpoint, model=model.state_dict(), optimizer=optimizer.state_dict(),
                            schedule=schedule.state_dict(), epoch=epoch, step=step, fingerprint=fingerprint,
                            finished=finished)
        if on_epoch is not None and rank == 0:
            on_epoch(epoch, summary)
        if world > 1:
            dist.barrier()
    bar.close()
    if world > 1:
        check_replicas_identical(model)  # cheap, and a silent desync would waste a whole run
    return model
