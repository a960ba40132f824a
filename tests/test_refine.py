"""The sparse sub-cell refinement (model.refine_grid, sacpose/refine.py): windows, gathers, pooled
targets, and the model that matches again on the sub-cells."""

from dataclasses import replace

import pytest
import torch

from sacpose import SACPose
from sacpose.config import LossConfig, ModelConfig
from sacpose.losses import match_targets, pool_surface_points, window_targets
from sacpose.refine import gather_rows, parent_cells, window_cells
from tests.test_model import TINY, is_rotation, make_batch, params_without_grad, surface_batch

REFINE = replace(TINY, patch_embed="conv", points="match", keypoints="dense", match_grid=8, refine_grid=16,
                 refine_dim=32)
LOSSES = LossConfig(geometry_weight=1.0, match_weight=1.0, match_radius=2.0)


def test_each_sub_cell_has_the_cell_it_lies_in_as_parent():
    parent = parent_cells(16, 8).view(16, 16)
    for r in range(16):
        for c in range(16):
            assert parent[r, c] == (r // 2) * 8 + c // 2


@pytest.mark.parametrize("window", [2, 4, 6])
def test_a_window_holds_its_cells_sub_cells_and_stays_inside_the_grid(window):
    best = torch.arange(64)  # every cell of the 8x8 grid
    index = window_cells(best, 8, 16, window)  # (64, W^2)
    assert index.shape == (64, window * window)
    assert ((index >= 0) & (index < 256)).all()
    for cell in range(64):
        rows, cols = index[cell] // 16, index[cell] % 16
        assert len(set(index[cell].tolist())) == window * window  # distinct sub-cells
        assert rows.max() - rows.min() == window - 1 and cols.max() - cols.min() == window - 1  # one square block
        own = {(2 * (cell // 8) + a) * 16 + 2 * (cell % 8) + b for a in range(2) for b in range(2)}
        assert own <= set(index[cell].tolist())  # the matched cell's own 2x2 sub-cells
    # away from the border the block is centred on them: a ring of (W - 2) / 2 on every side
    centre = window_cells(torch.tensor([3 * 8 + 4]), 8, 16, window)[0]
    assert int(centre.min()) == (6 - (window - 2) // 2) * 16 + 8 - (window - 2) // 2


def test_gather_rows_is_indexing_each_batch_row():
    x = torch.randn(3, 10, 5)
    index = torch.randint(0, 10, (3, 4, 6))
    want = torch.stack([x[d][index[d]] for d in range(3)])  # (3, 4, 6, 5)
    assert torch.equal(gather_rows(x, index), want)


def test_pooled_surface_points_are_the_weighted_means_of_the_sub_cells():
    g = torch.Generator().manual_seed(0)
    points, weight = torch.rand(2, 256, 3, generator=g), torch.rand(2, 256, generator=g)
    weight[weight < 0.3] = 0.0
    pooled, pooled_weight = pool_surface_points(points, weight, 16, 2)
    assert pooled.shape == (2, 64, 3) and pooled_weight.shape == (2, 64)
    block = [(2 * 2 + a) * 16 + 2 * 5 + b for a in range(2) for b in range(2)]  # cell (2, 5)
    w = weight[1, block]
    assert torch.allclose(pooled[1, 2 * 8 + 5], (points[1, block] * w[:, None]).sum(0) / w.sum(), atol=1e-6)
    assert torch.allclose(pooled_weight[1, 2 * 8 + 5], w.mean())
    empty = torch.zeros(1, 256)  # no object anywhere: weight 0, and no division by zero
    pooled, pooled_weight = pool_surface_points(points[:1], empty, 16, 2)
    assert torch.isfinite(pooled).all() and (pooled_weight == 0).all()


def test_window_targets_give_the_true_sub_cells_place_in_the_window_or_none():
    window = torch.tensor([[[10, 11, 26, 27], [0, 1, 16, 17]]])  # (1, 2, 4)
    targets = torch.tensor([[27, 5]])  # the first inside its window (place 3), the second outside
    assert window_targets(targets, window).tolist() == [[3, -1]]
    assert window_targets(torch.tensor([[-1, 16]]), window).tolist() == [[-1, 2]]


def test_refine_grid_must_be_twice_the_match_grid_on_a_stem_stage():
    with pytest.raises(ValueError, match="refine_grid"):
        replace(REFINE, refine_grid=32)  # not 2 x match_grid
    with pytest.raises(ValueError, match="refine_grid"):
        replace(REFINE, match_grid=0, refine_grid=16)
    with pytest.raises(ValueError, match="refine_grid"):
        replace(REFINE, matcher="sinkhorn")
    with pytest.raises(ValueError, match="refine_window"):
        replace(REFINE, refine_window=3)
    assert REFINE.points_grid == 16 and ModelConfig().refine_grid == 0


def test_the_sub_cells_solve_the_rotation_and_train_every_parameter():
    torch.manual_seed(0)
    model = SACPose(REFINE, LOSSES)
    losses = model.compute_losses(surface_batch(2, REFINE.image_size, REFINE.points_grid))
    losses["loss"].backward()
    assert losses["refine_geo"] > 0 and losses["refine_match"] > 0 and losses["match"] > 0
    assert torch.isfinite(losses["loss"]) and params_without_grad(model) == []
    model.eval()
    b = make_batch(2, REFINE.image_size)
    with torch.no_grad():
        out = model(b["query"], b["ref"], reconstruct=False)
    assert out["refine_points_query"].shape == out["refine_points_ref"].shape == (2, 256, 3)
    assert out["refine_logits"].shape == out["refine_window"].shape == (2, 256, 16)
    assert is_rotation(out["dR"]) and is_rotation(out["dR_cells"]) and not torch.allclose(out["dR"], out["dR_cells"])
    assert is_rotation(model.predict_rotation(b["query"], b["ref"]))  # the test-time views through the sub-cells


def test_a_sub_cell_matches_only_within_the_window_of_its_cells_best_match():
    """x^R of a query sub-cell moves when a reference sub-cell inside its window changes, and not
    when one outside it does; the window follows the coarse match."""
    torch.manual_seed(0)
    model = SACPose(REFINE, LOSSES).eval()
    sub = model.subcells
    B, m, C = 1, 64, REFINE.embed_dim
    local = torch.randn(2 * B, 256, REFINE.refine_dim)
    query_cells, image_cells = torch.randn(B, m, C), torch.randn(2 * B, m, C)
    scores = torch.full((B, m, m), -10.0)
    scores[0, :, 27] = 10.0  # every query cell's best match: reference cell (3, 3), sub-cells rows/cols 6-7
    conf, mask = torch.ones(B, m), torch.ones(B, 256)
    with torch.no_grad():
        base = sub(local, query_cells, image_cells, scores, conf, mask)
        assert (base["refine_window"][0, 0] == window_cells(torch.tensor(27), 8, 16, 4)).all()
        inside, outside = local.clone(), local.clone()
        inside[1, 7 * 16 + 7] += 5.0  # a reference sub-cell of the window (rows and cols 5-8)
        outside[1, 0] += 5.0  # one far from it
        moved_in = sub(inside, query_cells, image_cells, scores, conf, mask)["refine_points_ref"]
        moved_out = sub(outside, query_cells, image_cells, scores, conf, mask)["refine_points_ref"]
    assert (moved_in - base["refine_points_ref"]).abs().max() > 1e-4
    assert torch.allclose(moved_out, base["refine_points_ref"])


def test_sub_cell_match_targets_are_the_nearest_reference_sub_cell_in_the_window():
    """With both images the same (dR = I, the same surface points), every query sub-cell on the object
    is its own true match, and its cell's window around the same cell holds it."""
    g = torch.Generator().manual_seed(2)
    points = torch.rand(1, 256, 3, generator=g)
    weight = torch.ones(1, 256)
    targets = match_targets(points, weight, points, weight, torch.eye(3)[None], 0.05)
    assert (targets[0] == torch.arange(256)).all()
    window = window_cells(parent_cells(16, 8)[None], 8, 16, 4)  # (1, 256, 16): each sub-cell's own cell matched
    place = window_targets(targets, window)
    assert (place >= 0).all() and (window.gather(2, place[..., None])[..., 0] == targets).all()
