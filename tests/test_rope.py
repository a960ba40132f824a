"""sacpose.rope: 2D RoPE attention scores depend only on relative (continuous) position."""

import pytest
import torch

from sacpose.rope import RoPE2D, apply_rope, grid_positions, positions_to_uv, uv_to_positions


def scores(q, k, pos_q, pos_k, rope):
    """(1, nh, N, hs) queries/keys at (N, 2) positions -> (1, nh, N, M) dot-product scores."""
    return apply_rope(q, rope(pos_q)) @ apply_rope(k, rope(pos_k)).mT


@pytest.mark.parametrize("head_dim", [8, 32, 64])
def test_scores_depend_only_on_relative_position(head_dim):
    gen = torch.Generator().manual_seed(0)
    rope = RoPE2D(head_dim)
    q = torch.randn(1, 2, 5, head_dim, generator=gen)
    k = torch.randn(1, 2, 7, head_dim, generator=gen)
    pos_q = torch.rand(5, 2, generator=gen) * 6  # continuous (y, x), like keypoints
    pos_k = torch.rand(7, 2, generator=gen) * 6
    s = scores(q, k, pos_q, pos_k, rope)
    for shift in ([3.0, 0.0], [0.0, -2.5], [1.7, 4.2]):
        t = torch.tensor(shift)
        assert torch.allclose(scores(q, k, pos_q + t, pos_k + t, rope), s, atol=1e-4)
    # ...and they do depend on the relative position (on each axis separately)
    for shift in ([1.0, 0.0], [0.0, 1.0]):
        assert not torch.allclose(scores(q, k, pos_q + torch.tensor(shift), pos_k, rope), s, atol=1e-3)


def test_rope_preserves_norm_and_zero_position_is_identity():
    rope = RoPE2D(16)
    x = torch.randn(2, 3, 4, 16)
    pos = torch.rand(2, 4, 2) * 10
    assert torch.allclose(apply_rope(x, rope(pos)).norm(dim=-1), x.norm(dim=-1), atol=1e-5)
    assert torch.allclose(apply_rope(x, rope(torch.zeros(2, 4, 2))), x)


def test_rotation_of_each_axis_pair_is_croco_rotate_half():
    """Channel k of each axis half turns with channel k + hs/4 by the angle pos * inv_freq[k]
    (CroCo's rotate-half layout, which its checkpoints were trained with)."""
    head_dim, base = 16, 100.0
    rope = RoPE2D(head_dim, base)
    x = torch.randn(2, 3, 5, head_dim, dtype=torch.float64)
    pos = torch.rand(5, 2, dtype=torch.float64) * 8  # (y, x)
    got = apply_rope(x, tuple(t.double() for t in rope(pos)))
    q = head_dim // 4
    inv_freq = 1.0 / base ** (torch.arange(0, 2 * q, 2, dtype=torch.float64) / (2 * q))  # (q,)
    for axis in (0, 1):  # y half, then x half
        a, b = x[..., 2 * q * axis:2 * q * axis + q], x[..., 2 * q * axis + q:2 * q * (axis + 1)]
        angle = pos[:, axis, None] * inv_freq  # (5, q)
        want = torch.cat([a * angle.cos() - b * angle.sin(), b * angle.cos() + a * angle.sin()], dim=-1)
        assert torch.allclose(got[..., 2 * q * axis:2 * q * (axis + 1)], want, atol=1e-6)


def test_batched_positions_broadcast_over_heads():
    rope = RoPE2D(8)
    cos, sin = rope(torch.rand(3, 5, 2))
    assert cos.shape == sin.shape == (3, 1, 5, 8)
    assert rope(torch.rand(5, 2))[0].shape == (1, 5, 8)


def test_bad_head_dim():
    with pytest.raises(ValueError, match="head_dim=6"):
        RoPE2D(6)


def test_position_contract_patch_centres_and_keypoints():
    pos = grid_positions(4, 4)
    assert pos[1].tolist() == [0.0, 1.0]  # row-major: second token is row 0, column 1 (y, x)
    uv = positions_to_uv(pos, 4, 4)
    assert uv[1].tolist() == [0.375, 0.125]  # (u, v): u from the column, v from the row
    assert torch.allclose(uv_to_positions(uv, 4, 4), pos)
