"""L_match's targets (the rendered correspondences) and its NLL of the dual-softmax match probabilities."""

import torch

from sacpose.geometry import random_rotations
from sacpose.losses import match_loss, match_targets


def test_match_targets_name_the_nearest_reference_keypoint_within_the_radius():
    """Each query keypoint's target is the reference keypoint nearest its moved surface point, -1 for
    one far from every reference point; reference keypoints off the object are never a target."""
    gen = torch.Generator().manual_seed(5)
    R = random_rotations(2, gen)  # (2, 3, 3)
    query = 0.4 * torch.randn(2, 6, 3, generator=gen)
    ref = query @ R.mT + 0.01 * torch.randn(2, 6, 3, generator=gen)  # the same points seen from the reference
    ref_weight = torch.ones(2, 6)
    ref_weight[1, 2] = 0  # a reference keypoint off the object
    query[0, 5] += 3.0  # a query keypoint far from every reference point: no match
    hard = match_targets(query, torch.ones(2, 6), ref, ref_weight, R, radius=0.15)
    assert hard[0, 5] == -1 and hard[1, 2] == -1 and hard[0, 0] == 0
    assert (hard[1] != 2).all()
    off_object = torch.ones(2, 6)
    off_object[0, 1] = 0  # a query keypoint on the background has no target
    assert match_targets(query, off_object, ref, ref_weight, R, radius=0.15)[0, 1] == -1


def test_match_loss_is_the_nll_of_the_dual_softmax_at_the_true_neighbour():
    targets = torch.tensor([[0, 2, -1]])  # (1, 3): the third query keypoint matches nothing
    logits = torch.full((1, 3, 3), -8.0).scatter(-1, torch.tensor([[[0], [2], [1]]]), 8.0)  # mutual peaks
    shifted = torch.full((1, 3, 3), -8.0).scatter(-1, torch.tensor([[[1], [0], [2]]]), 8.0)  # each one off
    dual = lambda s: torch.log_softmax(s, dim=-1) + torch.log_softmax(s, dim=-2)  # noqa: E731
    assert match_loss(dual(logits), targets) < 0.01 < 1.0 < match_loss(dual(shifted), targets)
    expected = -(dual(logits)[0, 0, 0] + dual(logits)[0, 1, 2]) / 2  # the mean over the matched rows
    assert torch.allclose(match_loss(dual(logits), targets), expected)
    assert match_loss(dual(logits), torch.full((1, 3), -1)) == 0  # no match at all: no loss
