"""The training loop: resume equals an uninterrupted run, NaN guard, DDP on 2 CPU processes."""
import os
import socket
from pathlib import Path
from dataclasses import replace

import pytest
import torch
import torch.multiprocessing as mp
from torch.utils.data import DataLoader, Dataset

from sacpose.model import SACPose
from sacpose.training import (COMPILE_MIN_STEPS, LossModule, NonFiniteLoss, TrainConfig, compile_step, make_optimizer,
                              make_schedule, optimisation_step, train)
from tests.tiny import TINY_LOSS, TINY_MODEL

ROOT = Path(__file__).resolve().parents[1]

TINY = TINY_MODEL


class RandomPairs(Dataset):
    """Seeded random pairs; the order changes per epoch from (seed, epoch) like the real loader."""

    def __init__(self, n=8, size=32, rank=0, world=1):
        self.n, self.size, self.rank, self.world, self.epoch = n, size, rank, world, 0

    def set_epoch(self, epoch):
        self.epoch = epoch

    def __len__(self):
        return self.n // self.world

    def __getitem__(self, i):
        order = torch.randperm(self.n, generator=torch.Generator().manual_seed(100 + self.epoch))
        index = int(order[i * self.world + self.rank])
        g = torch.Generator().manual_seed(index)
        s = self.size
        q, r = torch.rand(3, s, s, generator=g), torch.rand(3, s, s, generator=g)
        angle = torch.rand(1, generator=g).item()
        c, si = torch.cos(torch.tensor(angle)), torch.sin(torch.tensor(angle))
        dR = torch.tensor([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
        mask = torch.zeros(1, s, s)
        mask[:, 4:-4, 4:-4] = 1
        return {"query": q, "ref": r, "query_mask": mask, "ref_mask": mask, "dR": dR, "pair_id": index}


def _model(seed=0):
    torch.manual_seed(seed)
    return SACPose(TINY, TINY_LOSS)


def _cfg(**kw):
    return TrainConfig(**{"epochs": 2, "batch_size": 4, "lr": 1e-3, "warmup_steps": 0, "workers": 0,
                          "device": "cpu", **kw})


class Interrupt(Exception):
    pass


def test_resume_after_interruption_equals_uninterrupted_run(tmp_path):
    loader = DataLoader(RandomPairs(), batch_size=4)
    reference = train(_model(), loader, _cfg(), tmp_path / "a" / "last.pt", "fp")

    def stop_after_first_epoch(epoch, _summary):
        if epoch == 0:
            raise Interrupt

    with pytest.raises(Interrupt):
        train(_model(), loader, _cfg(), tmp_path / "b" / "last.pt", "fp", on_epoch=stop_after_first_epoch)
    resumed = train(_model(seed=123), loader, _cfg(), tmp_path / "b" / "last.pt", "fp")
    for (name, a), (_, b) in zip(reference.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), name


def test_checkpoint_of_other_params_is_not_resumed(tmp_path):
    """An interrupted run's checkpoint, then a run with other params (another fingerprint): from scratch."""
    loader = DataLoader(RandomPairs(), batch_size=4)

    def stop_after_first_epoch(epoch, _summary):
        if epoch == 0:
            raise Interrupt

    with pytest.raises(Interrupt):  # unfinished: resumable, were the fingerprint the same
        train(_model(), loader, _cfg(), tmp_path / "last.pt", "fp-one", on_epoch=stop_after_first_epoch)
    assert torch.load(tmp_path / "last.pt", weights_only=False)["epoch"] == 0
    other = _cfg(lr=3e-4)  # the changed params the fingerprint "fp-two" stands for
    restarted = train(_model(), loader, other, tmp_path / "last.pt", "fp-two")
    fresh = train(_model(), loader, other, tmp_path / "fresh" / "last.pt", "fp-two")
    for (name, a), (_, b) in zip(fresh.state_dict().items(), restarted.state_dict().items()):
        assert torch.equal(a, b), name  # a resumed run would carry fp-one's first epoch (lr 1e-3)
    assert torch.load(tmp_path / "last.pt", weights_only=False)["fingerprint"] == "fp-two"


def test_nan_loss_stops_with_step_ids_and_terms(tmp_path):
    model = _model()
    original = model.compute_losses

    def poisoned(batch):
        losses = original(batch)
        losses["rot"] = losses["rot"] * float("nan")
        losses["loss"] = losses["loss"] + losses["rot"]
        return losses

    model.compute_losses = poisoned
    with pytest.raises(NonFiniteLoss, match=r"step 0: terms .*'rot': nan.*pair_id \[\d+, \d+, \d+, \d+\]"):
        train(model, DataLoader(RandomPairs(), batch_size=4), _cfg(), tmp_path / "last.pt", "fp")


def test_grad_clip_zero_is_off_and_a_positive_norm_clips(tmp_path):
    """One step from the same weights and batch. grad_clip 0 is off: the same weights as a clip no norm
    reaches (clip_grad_norm_ at max_norm 0 would zero every gradient, and AdamW would not move at all).
    A positive grad_clip leaves the gradient the step used at that norm."""
    batch = next(iter(DataLoader(RandomPairs(), batch_size=4)))

    def one_step(grad_clip):
        cfg = _cfg(grad_clip=grad_clip, weight_decay=0.0, schedule="constant")
        model = _model()
        optimizer = make_optimizer(model, cfg)
        optimisation_step(LossModule(model), batch, 0, optimizer, make_schedule(optimizer, cfg, 1), cfg)
        grad_norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in model.parameters() if p.grad is not None]))
        return model.state_dict(), float(grad_norm)

    initial = _model().state_dict()
    off, off_norm = one_step(0.0)
    unreached, _ = one_step(1e9)
    assert any(not torch.equal(off[k], initial[k]) for k in initial)
    assert all(torch.equal(off[k], unreached[k]) for k in initial)
    assert off_norm > 1e-2
    _, clipped_norm = one_step(off_norm / 10)
    assert clipped_norm == pytest.approx(off_norm / 10, rel=1e-4)


def test_compile_auto_only_for_runs_long_enough_to_pay_for_it():
    net = LossModule(_model())
    assert compile_step(net, _cfg(compile="auto"), COMPILE_MIN_STEPS - 1) is None
    assert compile_step(net, _cfg(compile="never"), 10 * COMPILE_MIN_STEPS) is None
    assert compile_step(net, _cfg(compile="auto"), COMPILE_MIN_STEPS) is not None
    assert compile_step(net, _cfg(compile="always"), 1) is not None


def test_deterministic_seeding_sets_the_eager_flag_and_compiling_the_compilers_too():
    import subprocess
    import sys
    # a fresh process: the flags are global, and whether torch._inductor was imported is the point
    script = """
import sys, torch
from sacpose.training import seed_everything, compile_step, LossModule
from tests.test_training import _cfg, _model
seed_everything(0, deterministic=True)
eager = (torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled(),
         'torch._inductor' in sys.modules)
compile_step(LossModule(_model()), _cfg(compile='always'), 1)
import torch._inductor.config as inductor_config
print(eager, inductor_config.deterministic)
"""
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split("\n")[-2] == "(True, True, False) True"


def test_compiled_training_matches_eager_and_runs_a_partial_batch_eagerly(tmp_path, monkeypatch):
    """train.compile=always: full batches go through torch.compile, an epoch's last partial batch
    through the eager module (no second compile); the weights end where the eager run's do,
    up to the rounding of fused kernels."""
    calls, real_compile = [], torch.compile

    def spy(net, **options):
        compiled = real_compile(net, **options)

        def forward(batch):
            calls.append(len(batch["dR"]))
            return compiled(batch)
        return forward

    monkeypatch.setattr(torch, "compile", spy)

    def small_model():  # the fewest kernels to compile: no decoder, no keypoint queries
        torch.manual_seed(0)
        return SACPose(replace(TINY, keypoints="dense"), replace(TINY_LOSS, rec_weight=0.0))

    loader = DataLoader(RandomPairs(n=10), batch_size=4)  # 4, 4, 2 pairs: three steps an epoch
    eager = train(small_model(), loader, _cfg(compile="never"), tmp_path / "eager" / "last.pt", "fp")
    assert calls == []
    compiled = train(small_model(), loader, _cfg(compile="always"), tmp_path / "compiled" / "last.pt", "fp")
    assert calls == [4, 4, 4, 4]  # two epochs of two full batches; the partial ones ran eagerly
    for (name, a), (_, b) in zip(eager.state_dict().items(), compiled.state_dict().items()):
        assert torch.allclose(a, b, atol=1e-4, rtol=1e-3), (name, float((a - b).abs().max()))
    assert any(not torch.equal(a, b) for a, b in zip(eager.state_dict().values(), small_model().state_dict().values()))


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ddp_worker(rank, world, port, out_dir):
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank))
    torch.set_num_threads(1)
    import torch.distributed as dist
    model = _model()
    loader = DataLoader(RandomPairs(rank=rank, world=world), batch_size=2)
    train(model, loader, _cfg(epochs=1), out_dir / f"rank{rank}" / "last.pt", "fp")
    torch.save(model.state_dict(), out_dir / f"weights{rank}.pt")
    dist.destroy_process_group()


def test_ddp_two_cpu_processes_end_with_identical_weights(tmp_path):
    mp.spawn(_ddp_worker, args=(2, _free_port(), tmp_path), nprocs=2, join=True)
    a, b = torch.load(tmp_path / "weights0.pt"), torch.load(tmp_path / "weights1.pt")
    initial = _model().state_dict()
    assert any(not torch.equal(a[k], initial[k]) for k in a), "training changed nothing"
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_per_epoch_scoring_subset_is_evenly_spaced_and_capped():
    from pipeline.stages.train import evenly_spaced
    picked = evenly_spaced(4248, 1024)  # the default's validation pairs, train.val_pairs_per_epoch
    gaps = [b - a for a, b in zip(picked, picked[1:])]
    assert len(picked) == 1024 and picked[0] == 0 and min(gaps) >= 4 and max(gaps) <= 5
    assert picked[-1] >= 4248 - 5  # the whole split is spanned, not its first objects
    assert evenly_spaced(10, 0) == list(range(10)) and evenly_spaced(10, 25) == list(range(10))
