"""Overfitting proves the whole chain is consistent: render labels, losses, wSVD, symmetric training.

8 fixed pairs of a small pyrender render of a coloured, asymmetric object (cameras from
`render.sample_cameras`, R world-to-camera OpenCV, dR = R_ref @ R_query^T), cropped around the
mask and resized as the loader does (`sacpose.preprocess.prepare_view`), with each patch's surface
point from the rendered depth (`patch_surface_points`, for L_geo and L_match); the model of
params.yaml (dense keypoints, and again with learned ones) trains for at most 300 CPU steps and must bring the pairs' mean rotation error (eval
mode, `estimate` of the pair as given, query side only: the memorised pairs, not their mirror images) below 10 degrees.

What an inconsistency does here (checked by patching the code once, not kept as tests):
- the reversed direction of symmetric training given dR instead of dR^T: the error stalls at
  77 deg after 160 steps;
- a transposed dR in L_pts only: the rotation still fits through L_rot and wSVD, but the model
  gives up on its points and the mean confidence ends near 0.2 (vs 0.7): asserted below.
A label convention flipped consistently everywhere cannot be seen by memorising 8 pairs; the
label convention itself is pinned by the render/preprocess tests and by test_model's OpenCV-axes
and points-loss test.

Run with `-s` to see the curve.
"""

import dataclasses
import math
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from pipeline.params import load_params
from sacpose import SACPose, angular_error_deg
from sacpose.preprocess import patch_surface_points, prepare_view

render = pytest.importorskip("render")

N_PAIRS, RENDER_SIZE, IMAGE_SIZE, MAX_STEPS, EVAL_EVERY, TARGET_DEG, STOP_DEG = 8, 128, 64, 300, 20, 10.0, 5.0


def asymmetric_object() -> trimesh.Trimesh:
    """Box body, side arm, ball and cone in four colours: no rotational symmetry."""
    def part(mesh, rgb, move):
        mesh.apply_translation(move)
        mesh.visual.vertex_colors = np.array([*rgb, 255], dtype=np.uint8)
        return mesh

    arm = trimesh.creation.cylinder(radius=0.07, height=0.5)
    arm.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0, 1, 0]))
    mesh = trimesh.util.concatenate([
        part(trimesh.creation.box(extents=[0.6, 0.35, 0.25]), (200, 40, 40), [0, 0, 0]),
        part(arm, (40, 180, 60), [0.35, 0.1, 0.05]),
        part(trimesh.creation.icosphere(subdivisions=2, radius=0.14), (40, 70, 220), [-0.2, -0.12, 0.2]),
        part(trimesh.creation.cone(radius=0.09, height=0.3), (230, 200, 30), [0.05, 0.15, 0.1]),
    ])
    lo, hi = mesh.bounds
    mesh.apply_translation(-(lo + hi) / 2)
    mesh.apply_scale(1.0 / (hi - lo).max())  # protocol normalisation: centred, longest side 1
    return mesh


def fixed_pairs(grid: int = IMAGE_SIZE // 16) -> dict[str, torch.Tensor]:
    """The loader's batch contract for N_PAIRS ordered pairs under 90 degrees, with the per-patch
    surface points of a ``grid`` x ``grid`` model (from the rendered depth) for L_geo and L_match."""
    rng = np.random.default_rng([0, 5])
    cfg = render.RenderConfig(image_size=RENDER_SIZE, save_depth=True)
    cameras = render.sample_cameras(rng, 16, RENDER_SIZE, cfg.hfov_deg, cfg.radius_range)
    # No skip without a renderer: `make test` installs EGL, so its absence is a failure.
    with render.make_renderer(cfg) as renderer:
        views = renderer.render(asymmetric_object(), cameras, render.sample_lighting(rng))
    R = [np.asarray(c.R, dtype=np.float64) for c in cameras]
    candidates = [(i, j) for i in range(16) for j in range(16) if i != j
                  and np.degrees(np.arccos(np.clip((np.trace(R[j] @ R[i].T) - 1) / 2, -1, 1))) < 90]
    pairs = [candidates[k] for k in rng.choice(len(candidates), N_PAIRS, replace=False)]

    crops = [prepare_view(np.dstack([v.rgb, v.mask.astype(np.uint8) * 255]), IMAGE_SIZE) for v in views]
    surface = [patch_surface_points(v.depth, (0.0, 0.0), c.K, c.R, c.position, crop[2], 0.0, IMAGE_SIZE, grid)
               for v, c, crop in zip(views, cameras, crops)]

    def images(idx):
        return torch.stack([crops[k][0] for k in idx])  # (8, 3, S, S) in [0, 1]

    def masks(idx):
        return torch.stack([crops[k][1] for k in idx])  # (8, 1, S, S) in {0, 1}

    def points(idx, part):
        return torch.from_numpy(np.stack([surface[k][part] for k in idx]))  # (8, G^2, 3) or (8, G^2)

    q, r = [i for i, _ in pairs], [j for _, j in pairs]
    return {"query": images(q), "ref": images(r), "query_mask": masks(q), "ref_mask": masks(r),
            "dR": torch.tensor(np.stack([R[j] @ R[i].T for i, j in pairs]), dtype=torch.float32),
            "query_points": points(q, 0), "query_points_weight": points(q, 1),
            "ref_points": points(r, 0), "ref_points_weight": points(r, 1)}


def eval_error(model: SACPose, batch) -> float:
    model.eval()
    query, ref = model.inputs(batch["query"], batch["query_mask"]), model.inputs(batch["ref"], batch["ref_mask"])
    err = angular_error_deg(model.estimate(query, ref, views="given")["dR"], batch["dR"]).mean()
    model.train()
    return float(err)


OVERFIT_LR = 3e-4


def overfit(batch, max_steps: int = MAX_STEPS, **model_overrides) -> tuple[SACPose, list[tuple[int, float]]]:
    """Train params.yaml's model (with overrides) on `batch`; stop early below STOP_DEG. Returns the model and the curve."""
    torch.manual_seed(0)
    params = load_params(Path(__file__).resolve().parents[1] / "params.yaml")
    # Scored with the solver training uses (no test-time triangulation): this tests fitting. The
    # triangulation trusts x and y over z, as a trained model's errors warrant (0.03 against 0.12 on
    # validation); 8 memorised pairs' points err alike on every axis, and it turns their 2.4 deg into
    # 15.7 (docs/probes.md, sixteenth stop).
    model_overrides = {"triangulate_iters": 0, **model_overrides}
    model = SACPose(dataclasses.replace(params.model, **model_overrides), params.loss)
    # 3e-4, not params.yaml's 1e-3 (which the 16-pair, augmented CPU run prefers: docs/probes.md):
    # on 8 fixed pairs 1e-3 throws learned keypoints about (their soft-argmax positions move with
    # every step) and they stop fitting (111 deg after 300 steps)
    opt = torch.optim.AdamW(model.parameters(), lr=OVERFIT_LR, weight_decay=0.0)
    warmup = 20  # linear warm-up, then cosine decay over max_steps
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warmup) * 0.5 * (1 + math.cos(math.pi * s / max_steps)))
    curve, start = [(0, eval_error(model, batch))], time.perf_counter()
    for step in range(1, max_steps + 1):
        losses = model.compute_losses(batch)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        opt.step()
        sched.step()
        if step % EVAL_EVERY == 0 or step == max_steps:
            curve.append((step, eval_error(model, batch)))
            print(f"step {step:3d}  {time.perf_counter() - start:5.1f}s  loss {losses['loss'].item():.3f}  "
                  f"train err {losses['rot_error_deg'].item():6.2f}  eval err {curve[-1][1]:6.2f} deg")
            if curve[-1][1] < STOP_DEG:
                break
    print("curve (step, mean eval error deg):", [(s, round(e, 2)) for s, e in curve])
    return model, curve


def mean_confidence(model: SACPose, batch) -> float:
    """Mean confidence c of the query keypoints' correspondences (eval mode)."""
    model.eval()
    with torch.no_grad():
        query, ref = model.inputs(batch["query"], batch["query_mask"]), model.inputs(batch["ref"], batch["ref_mask"])
        return float(model(query, ref, reconstruct=False)["confidence"].mean())


@pytest.fixture
def one_thread():
    """One intra-op thread: the same float order (and curve) on any machine, and no spinning
    OpenMP threads when the 2 cores are shared."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# params.yaml as it is (dense keypoints, matched object points, L_geo and L_match), and the same
# with the paper's learned keypoints (mask-steered heatmaps, points sampled through the heatmaps).
LEARNED = {"keypoints": "learned", "n_kpt": 16, "keypoint_depth": 2, "match_grid": 0}


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [{}, LEARNED], ids=["params", "learned-keypoints"])
def test_overfit_eight_pairs(one_thread, overrides):
    model_cfg = dataclasses.replace(load_params(Path(__file__).resolve().parents[1] / "params.yaml").model, **overrides)
    batch = fixed_pairs(grid=model_cfg.points_grid)  # surface points on the grid the pose head solves on
    assert batch["query_mask"].mean(dim=(1, 2, 3)).min() > 0.1, "object not in view"
    model, curve = overfit(batch, **overrides)
    assert curve[-1][1] < TARGET_DEG, f"mean rotation error {curve[-1][1]:.1f} deg after {curve[-1][0]} steps"
    # L_pts must agree with L_rot and wSVD: then the point errors e fall and the confidences rise
    # (the optimum of c e - alpha log c is c = alpha / e). A transposed dR in L_pts alone leaves the
    # rotation trainable through L_rot, but the model then gives up on its points: c ends near 0.2.
    confidence = mean_confidence(model, batch)
    print(f"mean confidence {confidence:.3f}")
    assert confidence > 0.4, f"mean confidence {confidence:.2f}: L_pts disagrees with L_rot"
