"""Dustbin optimal transport (model.matcher=sinkhorn) and its loss."""

import torch

from sacpose.losses import assignment_loss
from sacpose.matching import log_optimal_transport


def test_real_rows_and_columns_of_the_assignment_sum_to_one():
    scores = 5.0 * torch.randn(3, 5, 7, generator=torch.Generator().manual_seed(0))
    assign = log_optimal_transport(scores, torch.tensor(0.5), iters=100).exp()  # (3, 6, 8)
    assert torch.allclose(assign[:, :5].sum(-1), torch.ones(3, 5), atol=1e-4)
    assert torch.allclose(assign[:, :, :7].sum(1), torch.ones(3, 7), atol=1e-4)


def test_a_cell_unlike_every_other_goes_to_the_dustbin_and_a_clear_match_does_not():
    scores = torch.full((1, 4, 3), -10.0)
    scores[0, [0, 1, 2], [1, 2, 0]] = 10.0  # query cells 0..2 each see one reference cell; cell 3 sees none
    assign = log_optimal_transport(scores, torch.tensor(0.0), iters=50).exp()[0]  # (5, 4)
    assert assign[[0, 1, 2], [1, 2, 0]].min() > 0.95
    assert assign[3, 3] > 0.99 and assign[3, :3].sum() < 0.01


def test_assignment_loss_prefers_the_true_assignment():
    truth = torch.tensor([[1, 2, 0, -1]])  # (1, 4); reference cells all seen
    seen_by = torch.tensor([[2, 0, 1]])
    good = torch.full((1, 4, 3), -10.0)
    good[0, [0, 1, 2], [1, 2, 0]] = 10.0
    bad = torch.full((1, 4, 3), -10.0)
    bad[0, [0, 1, 2], [0, 1, 2]] = 10.0
    loss = lambda s: assignment_loss(log_optimal_transport(s, torch.tensor(0.0), 50), truth, seen_by)  # noqa: E731
    assert loss(good) < 0.05 < 5.0 < loss(bad)


def test_matchability_loss_is_lowest_at_the_soft_match_probability_of_the_true_cell():
    from sacpose.losses import matchability_loss
    logits = torch.tensor([[[4.0, 0.0, 0.0], [0.0, 0.0, 0.0]]])  # (1, 2, 3)
    targets = torch.tensor([[0, -1]])  # cell 0 truly matches reference 0; cell 1 matches nothing
    p_true = torch.softmax(logits[0, 0], -1)[0]
    best = torch.stack([torch.logit(p_true), torch.tensor(-20.0)])[None]  # (1, 2)
    for shift in (-1.0, 1.0):
        assert matchability_loss(best, logits, targets) < matchability_loss(best + shift, logits, targets)


def test_soft_match_targets_peak_at_the_true_neighbour_and_spread_with_sigma():
    """loss.match_sigma: each matched query keypoint's target is a distribution over the reference
    keypoints, highest at the nearest to its moved surface point, narrowing to it as sigma -> 0;
    unmatched query keypoints and masked reference keypoints get none."""
    from sacpose.geometry import random_rotations
    from sacpose.losses import match_loss, match_targets, soft_match_targets
    gen = torch.Generator().manual_seed(5)
    R = random_rotations(2, gen)  # (2, 3, 3)
    query = 0.4 * torch.randn(2, 6, 3, generator=gen)
    ref = query @ R.mT + 0.01 * torch.randn(2, 6, 3, generator=gen)  # the same points seen from the reference
    ref_weight = torch.ones(2, 6)
    ref_weight[1, 2] = 0  # a reference keypoint off the object
    query[0, 5] += 3.0  # a query keypoint far from every reference point: no match
    hard = match_targets(query, torch.ones(2, 6), ref, ref_weight, R, radius=0.15)
    assert hard[0, 5] == -1 and hard[1, 2] == -1 and hard[0, 0] == 0
    wide, narrow = (soft_match_targets(query, ref, ref_weight, R, hard, s) for s in (0.3, 0.01))
    matched = hard >= 0
    assert torch.allclose(wide.sum(-1)[matched], torch.ones(int(matched.sum())), atol=1e-5)
    assert wide[~matched].abs().max() == 0 and wide[1, :, 2].abs().max() == 0
    assert torch.equal(wide.argmax(-1)[matched], hard[matched])
    assert (narrow.max(-1).values[matched] > 0.999).all() and (wide.max(-1).values[matched] < 0.99).all()
    # the loss of logits that put all mass on the true neighbour beats logits one place off
    logits = torch.full((2, 6, 6), -8.0).scatter(-1, hard.clamp_min(0)[..., None], 8.0)
    shifted = torch.full((2, 6, 6), -8.0).scatter(-1, (hard.clamp_min(0)[..., None] + 1) % 6, 8.0)
    assert match_loss(logits, hard, soft_targets=narrow) < 0.01 < 1.0 < match_loss(shifted, hard, soft_targets=narrow)
