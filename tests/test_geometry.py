"""sacpose.geometry, kornia pattern: smoke (batched / unbatched), bad shapes, float64 gradcheck,
invariants on random rotations, closed-form cases, and wSVD robustness."""

import math

import pytest
import torch

from sacpose import geometry as G

torch.set_default_dtype(torch.float32)


def rots(n=16, seed=0, dtype=torch.float64):
    return G.random_rotations(n, torch.Generator().manual_seed(seed), dtype=dtype)


def is_rotation(R, tol=1e-5):
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    return (torch.allclose(R @ R.mT, eye, atol=tol)
            and torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=tol))


# ----------------------------------------------------------------------------- smoke and shapes

@pytest.mark.parametrize("batch", [(), (4,), (2, 3)])
def test_smoke_shapes(batch):
    R = G.random_rotations(math.prod(batch) or 1).reshape(batch + (3, 3))
    assert G.matrix_to_rotation_6d(R).shape == batch + (6,)
    assert G.rotation_6d_to_matrix(torch.randn(batch + (6,))).shape == batch + (3, 3)
    assert G.angular_error_deg(R, R).shape == batch
    assert G.axis_angle_to_matrix(torch.randn(batch + (3,))).shape == batch + (3, 3)
    assert G.matrix_to_quaternion(R).shape == batch + (4,)
    assert G.matrix_to_axis_angle(R).shape == batch + (3,)
    assert G.rot_z(torch.zeros(batch)).shape == batch + (3, 3)
    x = torch.randn(batch + (10, 3))
    assert G.weighted_svd_rotation(x, x, torch.rand(batch + (10,))).shape == batch + (3, 3)


@pytest.mark.parametrize("fn, shape", [
    (G.matrix_to_rotation_6d, (4, 3, 4)), (G.rotation_6d_to_matrix, (4, 5)),
    (G.axis_angle_to_matrix, (4, 4)), (G.matrix_to_quaternion, (3,)), (G.matrix_to_axis_angle, (2, 9)),
    (G.quaternion_to_matrix, (4, 3)),
])
def test_bad_shape_raises_naming_shape(fn, shape):
    with pytest.raises(ValueError, match=str(tuple(shape)).replace("(", r"\(").replace(")", r"\)")):
        fn(torch.zeros(shape))


def test_bad_shapes_angular_error_and_wsvd():
    with pytest.raises(ValueError, match=r"\(3, 2\)"):
        G.angular_error_deg(torch.eye(3), torch.zeros(3, 2))
    with pytest.raises(ValueError, match=r"\(5, 2\)"):
        G.weighted_svd_rotation(torch.zeros(5, 2), torch.zeros(5, 2))
    with pytest.raises(ValueError, match=r"\(4,\)"):
        G.weighted_svd_rotation(torch.zeros(5, 3), torch.zeros(5, 3), torch.ones(4))


# ----------------------------------------------------------------------------- invariants

def test_random_rotations_are_rotations_and_seeded():
    R = rots(64)
    assert is_rotation(R, 1e-10)
    assert torch.equal(R, rots(64)) and not torch.equal(R, rots(64, seed=1))


def test_6d_round_trip_and_columns_convention():
    R = rots()
    d6 = G.matrix_to_rotation_6d(R)
    assert torch.allclose(d6[:, :3], R[:, :, 0]) and torch.allclose(d6[:, 3:], R[:, :, 1])  # columns
    assert torch.allclose(G.rotation_6d_to_matrix(d6), R, atol=1e-12)
    assert is_rotation(G.rotation_6d_to_matrix(torch.randn(32, 6, dtype=torch.float64)), 1e-10)


def test_quaternion_and_axis_angle_round_trips():
    R = rots(64)
    assert torch.allclose(G.quaternion_to_matrix(G.matrix_to_quaternion(R)), R, atol=1e-10)
    assert torch.allclose(G.axis_angle_to_matrix(G.matrix_to_axis_angle(R)), R, atol=1e-9)
    aa = torch.randn(64, 3, dtype=torch.float64)
    aa = aa * (torch.rand(64, 1, dtype=torch.float64) * 3.0 / aa.norm(dim=-1, keepdim=True))  # angles < 3 rad
    assert torch.allclose(G.matrix_to_axis_angle(G.axis_angle_to_matrix(aa)), aa, atol=1e-9)
    small = torch.tensor([[1e-9, -2e-9, 0.5e-9], [0.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(G.matrix_to_axis_angle(G.axis_angle_to_matrix(small)), small, atol=1e-12)


def test_angular_error():
    R = rots(32)
    assert torch.allclose(G.angular_error_deg(R, R), torch.zeros(32, dtype=R.dtype), atol=1e-5)
    axis = torch.nn.functional.normalize(torch.randn(32, 3, dtype=torch.float64), dim=-1)
    angle = torch.linspace(0.1, 3.1, 32, dtype=torch.float64)
    dR = G.axis_angle_to_matrix(axis * angle[:, None])
    assert torch.allclose(G.angular_error_deg(R, dR @ R), torch.rad2deg(angle), atol=1e-6)
    assert torch.allclose(G.angular_error_deg(R, R @ dR), torch.rad2deg(angle), atol=1e-6)


def test_closed_form_90_deg_about_x_and_rot_z():
    Rx = torch.tensor([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=torch.float64)
    assert torch.allclose(G.axis_angle_to_matrix(torch.tensor([math.pi / 2, 0, 0], dtype=torch.float64)), Rx)
    assert torch.allclose(G.matrix_to_axis_angle(Rx), torch.tensor([math.pi / 2, 0, 0], dtype=torch.float64))
    s = math.sqrt(0.5)
    assert torch.allclose(G.matrix_to_quaternion(Rx), torch.tensor([s, s, 0, 0], dtype=torch.float64))
    assert torch.allclose(G.angular_error_deg(torch.eye(3, dtype=torch.float64), Rx),
                          torch.tensor(90.0, dtype=torch.float64))
    Rz = G.rot_z(torch.tensor(math.pi / 2, dtype=torch.float64))
    assert torch.allclose(Rz @ torch.tensor([1.0, 0, 0], dtype=torch.float64),
                          torch.tensor([0.0, 1, 0], dtype=torch.float64), atol=1e-12)  # x -> y
    assert torch.allclose(Rz, G.axis_angle_to_matrix(torch.tensor([0, 0, math.pi / 2], dtype=torch.float64)))


# ----------------------------------------------------------------------------- gradcheck

def test_gradcheck():
    gen = torch.Generator().manual_seed(0)
    d6 = torch.randn(3, 6, dtype=torch.float64, generator=gen, requires_grad=True)
    aa = (torch.randn(3, 3, dtype=torch.float64, generator=gen) * 0.8).requires_grad_()
    R = rots(3).requires_grad_()
    R2 = rots(3, seed=5)
    assert torch.autograd.gradcheck(G.rotation_6d_to_matrix, (d6,))
    assert torch.autograd.gradcheck(G.matrix_to_rotation_6d, (R,))
    assert torch.autograd.gradcheck(G.axis_angle_to_matrix, (aa,))
    assert torch.autograd.gradcheck(G.axis_angle_to_matrix, (torch.zeros(1, 3, dtype=torch.float64,
                                                                         requires_grad=True),))
    assert torch.autograd.gradcheck(G.matrix_to_quaternion, (R,))
    assert torch.autograd.gradcheck(G.matrix_to_axis_angle, (R,))
    assert torch.autograd.gradcheck(lambda r: G.angular_error_deg(r, R2), (R,))
    x = torch.randn(2, 8, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    y = torch.randn(2, 8, 3, dtype=torch.float64, generator=gen, requires_grad=True)
    w = torch.rand(2, 8, dtype=torch.float64, generator=gen).add(0.1).requires_grad_()
    assert torch.autograd.gradcheck(G.weighted_svd_rotation, (x, y, w))


def test_wsvd_backward_matches_autograd_through_svd():
    """The closed-form backward equals autograd through torch.linalg.svd on generic input."""
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(4, 12, 3, dtype=torch.float64, generator=gen)
    y = torch.randn(4, 12, 3, dtype=torch.float64, generator=gen)
    G_up = torch.randn(4, 3, 3, dtype=torch.float64, generator=gen)
    H = torch.einsum("bni,bnj->bij", x, y).requires_grad_()
    U, S, Vh = torch.linalg.svd(H)
    d = torch.linalg.det(Vh.mT @ U.mT).sign()
    D = torch.diag_embed(torch.stack([torch.ones_like(d), torch.ones_like(d), d], -1))
    ((Vh.mT @ D @ U.mT) * G_up).sum().backward()
    x2 = x.clone().requires_grad_()
    R = G.weighted_svd_rotation(x2, y)
    (R * G_up).sum().backward()
    expected = torch.einsum("bij,bnj->bni", H.grad, y)  # chain rule through H = sum x y^T
    assert torch.allclose(x2.grad, expected, atol=1e-9)


# ----------------------------------------------------------------------------- wSVD behaviour

def test_wsvd_recovers_rotation_noiseless():
    R = rots(8, dtype=torch.float32)
    x = torch.randn(8, 48, 3)
    y = x @ R.mT  # y_i = R x_i
    assert torch.allclose(G.weighted_svd_rotation(x, y, torch.rand(8, 48) + 0.01), R, atol=1e-5)
    assert torch.allclose(G.weighted_svd_rotation(x, y), R, atol=1e-5)  # uniform weights
    assert torch.allclose(G.weighted_svd_rotation(x[0], y[0]), R[0], atol=1e-5)  # unbatched


def test_wsvd_reflection_is_fixed():
    x = torch.randn(64, 3, dtype=torch.float64)
    y = x * torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64)  # a pure reflection
    R = G.weighted_svd_rotation(x, y)
    assert is_rotation(R[None], 1e-10)


def test_wsvd_downweights_outliers():
    gen = torch.Generator().manual_seed(3)
    R = rots(4, seed=3)
    x = torch.randn(4, 60, 3, dtype=torch.float64, generator=gen)
    y = x @ R.mT + 0.01 * torch.randn(4, 60, 3, dtype=torch.float64, generator=gen)
    y[:, :20] = torch.randn(4, 20, 3, dtype=torch.float64, generator=gen) * 2.0  # one third outliers
    w = torch.ones(4, 60, dtype=torch.float64)
    err_uniform = G.angular_error_deg(G.weighted_svd_rotation(x, y, w), R)
    w[:, :20] = 1e-4
    err_weighted = G.angular_error_deg(G.weighted_svd_rotation(x, y, w), R)
    assert (err_weighted < 1.0).all() and (err_uniform > 3 * err_weighted).all()


@pytest.mark.parametrize("case", ["zero_weights", "tiny_weights", "collinear", "coincident", "all_zero_points"])
def test_wsvd_degenerate_no_nan(case):
    gen = torch.Generator().manual_seed(4)
    x = torch.randn(2, 16, 3, generator=gen)
    y = torch.randn(2, 16, 3, generator=gen)
    w = torch.rand(2, 16, generator=gen)
    if case == "zero_weights":
        w = torch.zeros(2, 16)
    elif case == "tiny_weights":
        w = w * 1e-30
    elif case == "collinear":
        x = torch.randn(2, 16, 1, generator=gen) * torch.tensor([1.0, 2.0, 3.0])
        y = x.clone()
    elif case == "coincident":
        x = torch.ones(2, 16, 3)
        y = torch.ones(2, 16, 3)
    else:
        x, y = torch.zeros(2, 16, 3), torch.zeros(2, 16, 3)
    x, y, w = x.requires_grad_(), y.requires_grad_(), w.requires_grad_()
    R = G.weighted_svd_rotation(x, y, w)
    loss = (R * torch.randn(2, 3, 3, generator=gen)).sum()
    loss.backward()
    assert torch.isfinite(R).all() and is_rotation(R.detach().double(), 1e-5)
    for t in (x, y, w):
        assert torch.isfinite(t.grad).all()


def test_centred_wsvd_recovers_a_rotation_whatever_the_shift_between_the_two_point_sets():
    g = torch.Generator().manual_seed(3)
    R = G.random_rotations(4, g)  # (4, 3, 3)
    x = torch.randn(4, 30, 3, generator=g, dtype=torch.float64)
    y = x @ R.double().mT + torch.randn(4, 1, 3, generator=g, dtype=torch.float64)  # shifted per pair
    w = torch.rand(4, 30, generator=g, dtype=torch.float64) + 0.1
    centred = G.weighted_svd_rotation(x, y, w, centre=True)
    assert torch.allclose(centred, R.double(), atol=1e-5)
    assert G.angular_error_deg(G.weighted_svd_rotation(x, y, w), R.double()).min() > 1.0  # the shift biases the plain fit


def _two_views_with_wrong_depths(seed: int, n: int = 4, m: int = 40):
    """Points seen by two cameras turned by R (shifted by t), and the same with every z replaced by noise."""
    g = torch.Generator().manual_seed(seed)
    R = G.random_rotations(n, g).double()
    x = torch.randn(n, m, 3, generator=g, dtype=torch.float64)
    y = x @ R.mT + torch.randn(n, 1, 3, generator=g, dtype=torch.float64)
    w = torch.rand(n, m, generator=g, dtype=torch.float64) + 0.1
    noisy_x, noisy_y = x.clone(), y.clone()
    noisy_x[..., 2] = torch.randn(n, m, generator=g, dtype=torch.float64)
    noisy_y[..., 2] = torch.randn(n, m, generator=g, dtype=torch.float64)
    return R, x, y, w, noisy_x, noisy_y


def test_triangulated_depths_from_the_true_rotation_are_the_true_depths_and_give_it_back():
    R, x, y, w, noisy_x, noisy_y = _two_views_with_wrong_depths(5)
    assert G.angular_error_deg(G.weighted_svd_rotation(noisy_x, noisy_y, w, centre=True), R).min() > 5.0
    # the translation comes from the noisy centroids, so one round leaves a shift in z; rounds converge
    src, dst = noisy_x, noisy_y
    for _ in range(30):
        src, dst = G.triangulate_depths(src, dst, w, R, prior=1e-9)
    assert torch.allclose(dst - dst.mean(-2, keepdim=True), (src @ R.mT) - (src @ R.mT).mean(-2, keepdim=True),
                          atol=1e-6)
    assert torch.allclose(src[..., 2] - src[..., 2].mean(-1, keepdim=True), x[..., 2] - x[..., 2].mean(-1, keepdim=True),
                          atol=1e-5)
    assert torch.allclose(G.weighted_svd_rotation(src, dst, w, centre=True), R, atol=1e-5)


def test_triangulation_leaves_consistent_depths_alone_and_a_strong_prior_keeps_the_monocular_ones():
    R, x, y, w, noisy_x, noisy_y = _two_views_with_wrong_depths(6)
    src, dst = G.triangulate_depths(x, y, w, R, prior=0.1)
    assert torch.allclose(src, x, atol=1e-9) and torch.allclose(dst, y, atol=1e-9)  # a fixed point
    src, dst = G.triangulate_depths(noisy_x, noisy_y, w, R, prior=1e6)
    assert torch.allclose(src, noisy_x, atol=1e-4) and torch.allclose(dst, noisy_y, atol=1e-4)
    assert torch.equal(src[..., :2], noisy_x[..., :2]) and torch.equal(dst[..., :2], noisy_y[..., :2])
    with pytest.raises(ValueError, match="prior"):
        G.triangulate_depths(x, y, w, R, prior=0.0)


# ----------------------------------------------------------------------------- rotation averaging

def test_chordal_mean_of_one_rotation_and_of_symmetric_perturbations_is_that_rotation():
    R = rots(8, seed=3)
    assert torch.allclose(G.chordal_mean(R[None]), R, atol=1e-10)
    turn = G.axis_angle_to_matrix(torch.randn(8, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4)) * 0.3)
    pair = torch.stack([R @ turn, R @ turn.mT])  # R turned by +w and by -w about one axis
    assert torch.allclose(G.chordal_mean(pair), R, atol=1e-10)
    assert is_rotation(G.chordal_mean(torch.stack([R, rots(8, seed=5), rots(8, seed=6)])))


def test_chordal_mean_weights_and_reflection():
    R, S = rots(6, seed=7), rots(6, seed=8)
    weights = torch.stack([torch.ones(6), torch.zeros(6)])
    assert torch.allclose(G.chordal_mean(torch.stack([R, S]), weights), R, atol=1e-10)
    near = G.chordal_mean(torch.stack([R, S]), torch.stack([torch.full((6,), 0.9), torch.full((6,), 0.1)]))
    assert (G.angular_error_deg(near, R) < G.angular_error_deg(near, S)).all()
    # two opposite half turns sum to a matrix of negative determinant: the result is still a rotation
    flip = G.axis_angle_to_matrix(torch.tensor([[math.pi, 0.0, 0.0]], dtype=torch.float64))
    assert is_rotation(G.chordal_mean(torch.stack([flip, torch.eye(3, dtype=torch.float64)[None]])))


def test_mirror_rotation_is_the_rotation_of_the_mirrored_scene():
    """F R F (F = diag(-1, 1, 1)): mirroring the points and the rotation commutes with applying it,
    the result is a rotation by the same angle, and mirroring twice is the identity."""
    R = G.random_rotations(64, torch.Generator().manual_seed(3), dtype=torch.float64)
    x = torch.randn(64, 10, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    M = G.mirror_rotation(R)
    F = torch.diag(torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64))
    assert torch.allclose(M, F @ R @ F, atol=1e-12)
    assert torch.allclose((x @ R.mT) @ F, (x @ F) @ M.mT, atol=1e-12)  # x @ F: the points mirrored (x negated)
    assert torch.allclose(torch.linalg.det(M), torch.ones(64, dtype=torch.float64), atol=1e-10)
    assert torch.allclose(G.angular_error_deg(torch.eye(3, dtype=torch.float64).expand_as(M), M),
                          G.angular_error_deg(torch.eye(3, dtype=torch.float64).expand_as(R), R), atol=1e-6)
    assert torch.equal(G.mirror_rotation(M), R)
    assert not torch.allclose(M, R, atol=1e-3)
    with pytest.raises(ValueError, match="mirror_rotation"):
        G.mirror_rotation(torch.zeros(3, 4))
