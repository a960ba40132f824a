"""Rotation geometry as pure, batched tensor functions (kornia style).

Conventions (see docs/protocol.md):
- Rotation matrices act on column vectors: x_b = R_ab @ x_a. Shapes are (..., 3, 3); every
  function accepts any number of leading batch dimensions, including none.
- 6D representation (Zhou et al. 2019): the first two COLUMNS of R, concatenated:
  d6 = [R[:, 0], R[:, 1]] (shape (..., 6)). Gram-Schmidt maps any 6D vector back to SO(3).
- Quaternions are (w, x, y, z), returned with w >= 0.
- Axis-angle is the rotation vector theta * axis, shape (..., 3), right-handed.
A bad shape raises ValueError naming the shape.
"""

from __future__ import annotations

from typing import Optional

import torch
import torch.nn.functional as F


def _check_tail(x: torch.Tensor, tail: tuple[int, ...], name: str, what: str) -> None:
    """Raise ValueError unless x has shape (..., *tail)."""
    if x.ndim < len(tail) or tuple(x.shape[x.ndim - len(tail):]) != tail:
        dims = ", ".join(str(t) for t in tail)
        raise ValueError(f"{name}: {what} must have shape (..., {dims}), got {tuple(x.shape)}")


# ----------------------------------------------------------------------------- 6D representation

def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation -> (..., 6): its first two columns [R[:, 0], R[:, 1]]."""
    _check_tail(R, (3, 3), "matrix_to_rotation_6d", "R")
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def rotation_6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; the two 3-vectors become columns 0 and 1."""
    _check_tail(d6, (6,), "rotation_6d_to_matrix", "d6")
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)  # columns


# ----------------------------------------------------------------------------- errors

def angular_error_deg(R_a: torch.Tensor, R_b: torch.Tensor) -> torch.Tensor:
    """Geodesic angle between rotations in degrees: arccos(clip((tr(R_a^T R_b) - 1) / 2, -1, 1)).

    (..., 3, 3), (..., 3, 3) -> (...). A metric (its gradient is infinite at 0 error).
    """
    _check_tail(R_a, (3, 3), "angular_error_deg", "R_a")
    _check_tail(R_b, (3, 3), "angular_error_deg", "R_b")
    trace = (R_a * R_b).sum(dim=(-2, -1))  # tr(R_a^T R_b)
    cos = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0)
    return torch.rad2deg(torch.arccos(cos))


# ----------------------------------------------------------------------------- elementary rotations

def rot_z(theta: torch.Tensor) -> torch.Tensor:
    """Rotation by theta (radians, shape (...)) about +z: [[c, -s, 0], [s, c, 0], [0, 0, 1]]."""
    c, s = torch.cos(theta), torch.sin(theta)
    o, z = torch.ones_like(theta), torch.zeros_like(theta)
    rows = [torch.stack([c, -s, z], -1), torch.stack([s, c, z], -1), torch.stack([z, z, o], -1)]
    return torch.stack(rows, dim=-2)


def mirror_rotation(R: torch.Tensor) -> torch.Tensor:
    """The rotation of the scene mirrored left-right: F R F with F = diag(-1, 1, 1) (OpenCV x right).

    (..., 3, 3) -> (..., 3, 3), again a rotation by the same angle; its own inverse. Written as the
    sign pattern F R F has (the entries that mix x with y or z change sign), not two products.
    """
    _check_tail(R, (3, 3), "mirror_rotation", "R")
    signs = torch.tensor([[1.0, -1.0, -1.0], [-1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]], dtype=R.dtype, device=R.device)
    return R * signs


def skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrix: skew(v) @ w = v x w."""
    _check_tail(v, (3,), "skew", "v")
    x, y, z = v.unbind(-1)
    o = torch.zeros_like(x)
    rows = [torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)]
    return torch.stack(rows, dim=-2)


def axis_angle_to_matrix(aa: torch.Tensor) -> torch.Tensor:
    """Rodrigues: (..., 3) rotation vector -> (..., 3, 3). Taylor form below 1e-4 rad (finite grads at 0)."""
    _check_tail(aa, (3,), "axis_angle_to_matrix", "aa")
    theta2 = (aa * aa).sum(-1)[..., None, None]  # (..., 1, 1)
    small = theta2 < 1e-8
    theta = torch.where(small, torch.ones_like(theta2), theta2).sqrt()
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / (theta * theta))
    K = skew(aa)
    eye = torch.eye(3, dtype=aa.dtype, device=aa.device).expand_as(K)
    return eye + a * K + b * (K @ K)


def quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternion (w, x, y, z), normalised here -> (..., 3, 3)."""
    _check_tail(q, (4,), "quaternion_to_matrix", "q")
    w, x, y, z = F.normalize(q, dim=-1).unbind(-1)
    rows = [
        torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ]
    return torch.stack(rows, dim=-2)


def _safe_sqrt(x: torch.Tensor) -> torch.Tensor:
    """sqrt(max(x, 0)) with a zero (not infinite) gradient where x <= 0."""
    pos = x > 0
    return torch.where(pos, torch.where(pos, x, torch.ones_like(x)).sqrt(), torch.zeros_like(x))


def matrix_to_quaternion(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 4) quaternion (w, x, y, z) with w >= 0.

    Shepperd's method: four candidate formulas, each divided by one of 2|w|, 2|x|, 2|y|, 2|z|;
    the one with the largest divisor is used, so no division by a small number.
    """
    _check_tail(R, (3, 3), "matrix_to_quaternion", "R")
    m = R.reshape(R.shape[:-2] + (9,)).unbind(-1)
    m00, m01, m02, m10, m11, m12, m20, m21, m22 = m
    q_abs = _safe_sqrt(torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22,
                                    1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1))  # (..., 4) = 2|q_i|
    cands = torch.stack([  # row i = 2 |q_i| * q (up to the sign of q_i)
        torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], -1),
        torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], -1),
        torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], -1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], -1),
    ], dim=-2)  # (..., 4, 4)
    cands = cands / (2.0 * q_abs[..., None].clamp_min(0.1))
    best = F.one_hot(q_abs.argmax(-1), 4).to(R.dtype)[..., None]  # (..., 4, 1)
    q = (cands * best).sum(-2)
    return torch.where(q[..., :1] < 0, -q, q)


def matrix_to_axis_angle(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 3) rotation vector with angle in [0, pi]."""
    _check_tail(R, (3, 3), "matrix_to_axis_angle", "R")
    q = matrix_to_quaternion(R)
    w, v = q[..., :1], q[..., 1:]
    sin_half = v.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, w)
    small = angle.abs() < 1e-6
    safe_angle = torch.where(small, torch.ones_like(angle), angle)
    ratio = torch.where(small, 0.5 - angle * angle / 48.0, torch.sin(safe_angle / 2.0) / safe_angle)
    return v / ratio


def random_rotations(n: int, generator: Optional[torch.Generator] = None,
                     dtype: torch.dtype = torch.float32, device=None) -> torch.Tensor:
    """(n, 3, 3) rotations uniform on SO(3) (normalised Gaussian quaternions)."""
    q = torch.randn(n, 4, generator=generator, dtype=torch.float64)
    return quaternion_to_matrix(q).to(dtype=dtype, device=device)


# ----------------------------------------------------------------------------- weighted SVD

class _OrthogonalFactor(torch.autograd.Function):
    """R = V diag(1, 1, det(V U^T)) U^T for H = U S V^T, with a closed-form, bounded backward.

    Writing H^T = R P with P = U diag(l) U^T, l = (s1, s2, det * s3), the derivative of R is
    R U Omega U^T with Omega_ij = K_ij / (l_i + l_j), K = U^T (R^T dH^T - dH R) U. The
    denominators are sums of singular values (not differences as in the generic SVD gradient),
    and are clamped at `eps`, so degenerate H (collinear points, zero weights) gives finite grads.
    """

    @staticmethod
    def forward(ctx, H: torch.Tensor, eps: float) -> torch.Tensor:
        U, S, Vh = torch.linalg.svd(H)
        V = Vh.mT
        det = torch.where(torch.linalg.det(V @ U.mT) < 0, -1.0, 1.0).to(H.dtype)  # (...,)
        sign = torch.stack([torch.ones_like(det), torch.ones_like(det), det], -1)  # (..., 3)
        R = (V * sign[..., None, :]) @ U.mT
        ctx.save_for_backward(U, S * sign, R)
        ctx.eps = eps
        return R

    @staticmethod
    def backward(ctx, grad_R: torch.Tensor):
        U, lam, R = ctx.saved_tensors
        A = U.mT @ R.mT @ grad_R @ U  # (..., 3, 3)
        den = (lam[..., :, None] + lam[..., None, :]).clamp_min(ctx.eps)
        B = (A - A.mT) / (2.0 * den)  # skew part of A_ij / (l_i + l_j)
        grad_H = -2.0 * (U @ B @ U.mT) @ R.mT
        return grad_H, None


def weighted_svd_rotation(x_src: torch.Tensor, x_dst: torch.Tensor,
                          weights: Optional[torch.Tensor] = None, eps: float = 1e-6,
                          centre: bool = False) -> torch.Tensor:
    """Rotation R minimising sum_i w_i ||x_dst_i - R x_src_i||^2 (rotation only, about the origin;
    with ``centre`` sum_i w_i ||x_dst_i - R x_src_i - t||^2 over R and t: Kabsch about the weighted
    centroids, so a shift common to one side's points does not bias R).

    x_src, x_dst: (..., N, 3); weights: (..., N) non-negative or None (uniform) -> R: (..., 3, 3).
    H = sum_i w_i x_src_i x_dst_i^T = U S V^T, R = V diag(1, 1, det(V U^T)) U^T (reflection fixed).
    Runs in float64 and casts back. H is normalised to unit Frobenius norm first (R is scale
    invariant) so `eps` bounds the gradient relative to the problem's scale: no NaN or inf in value
    or gradient for tiny weights, all-zero weights or degenerate (collinear, coincident) points.
    """
    _check_tail(x_src, (3,), "weighted_svd_rotation", "x_src")
    if x_dst.shape != x_src.shape:
        raise ValueError(f"weighted_svd_rotation: x_dst shape {tuple(x_dst.shape)} != x_src shape "
                         f"{tuple(x_src.shape)}; both must be (..., N, 3)")
    if weights is None:
        weights = torch.ones(x_src.shape[:-1], dtype=x_src.dtype, device=x_src.device)
    if weights.shape != x_src.shape[:-1]:
        raise ValueError(f"weighted_svd_rotation: weights must have shape {tuple(x_src.shape[:-1])}, "
                         f"got {tuple(weights.shape)}")
    with torch.autocast(x_src.device.type, enabled=False):  # float64 even inside a bf16 autocast region
        src, dst, w = x_src.double(), x_dst.double(), weights.double()
        if centre:
            share = (w / w.sum(dim=-1, keepdim=True).clamp_min(1e-12))[..., None]  # (..., N, 1)
            src = src - (share * src).sum(dim=-2, keepdim=True)
            dst = dst - (share * dst).sum(dim=-2, keepdim=True)
        H = torch.einsum("...n,...ni,...nj->...ij", w, src, dst)  # (..., 3, 3)
        H = H / (H.square().sum(dim=(-2, -1), keepdim=True) + eps * eps).sqrt()
        return _OrthogonalFactor.apply(H, eps).to(x_src.dtype)


def triangulate_depths(x_src: torch.Tensor, x_dst: torch.Tensor, weights: torch.Tensor, R: torch.Tensor,
                       prior: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Both point sets' depths (z) re-estimated from a rotation: (x_src, x_dst) with new z, (..., N, 3) each.

    Monocular points place x and y well (the pixel fixes them) and z poorly. Given R (..., 3, 3) and
    the translation between the weighted centroids (t = c_dst - R c_src), each pair's z_src, z_dst
    minimise ||R x_src + t - x_dst||^2 + prior ((z_src - z_src0)^2 + (z_dst - z_dst0)^2) with x, y
    fixed: a 2x2 linear solve per pair (two-view triangulation with the monocular depths as a prior;
    ``prior`` > 0 keeps it defined where R turns about the optical axis and z does not enter).
    """
    _check_tail(x_src, (3,), "triangulate_depths", "x_src")
    if prior <= 0:
        raise ValueError(f"triangulate_depths: prior must be > 0, got {prior}")
    share = (weights / weights.sum(dim=-1, keepdim=True).clamp_min(1e-12))[..., None]  # (..., N, 1)
    t = (share * x_dst).sum(-2, keepdim=True) - (share * x_src).sum(-2, keepdim=True) @ R.mT  # (..., 1, 3)
    a = R[..., None, :, 2]  # (..., 1, 3) what z_src adds to R x_src
    flat_src, flat_dst = x_src.clone(), x_dst.clone()
    flat_src[..., 2], flat_dst[..., 2] = 0.0, 0.0
    c = flat_src @ R.mT + t - flat_dst  # (..., N, 3) the residual at z = 0; z_dst enters as -e3
    a11, a12, a22 = (a * a).sum(-1) + prior, -a[..., 2], 1.0 + prior  # normal equations (..., 1)
    b1 = prior * x_src[..., 2] - (a * c).sum(-1)  # (..., N)
    b2 = prior * x_dst[..., 2] + c[..., 2]
    det = a11 * a22 - a12 * a12  # >= prior (1 + prior) > 0
    z_src, z_dst = (a22 * b1 - a12 * b2) / det, (a11 * b2 - a12 * b1) / det
    return (torch.cat([x_src[..., :2], z_src[..., None]], -1),
            torch.cat([x_dst[..., :2], z_dst[..., None]], -1))


def chordal_mean(rotations: torch.Tensor, weights: Optional[torch.Tensor] = None) -> torch.Tensor:
    """(K, ..., 3, 3) rotations -> (..., 3, 3) their chordal L2 mean: the rotation nearest (Frobenius)
    to sum_k w_k R_k, i.e. U diag(1, 1, det(U V^T)) V^T of its SVD (Hartley et al., rotation averaging).
    ``weights`` (K, ...) non-negative or None (uniform)."""
    _check_tail(rotations, (3, 3), "chordal_mean", "rotations")
    w = torch.ones(rotations.shape[:-2], dtype=torch.float64, device=rotations.device) if weights is None \
        else weights.double()
    M = (w[..., None, None] * rotations.double()).sum(dim=0)  # (..., 3, 3)
    U, _, Vh = torch.linalg.svd(M)
    det = torch.where(torch.linalg.det(U @ Vh) < 0, -1.0, 1.0).to(M.dtype)
    sign = torch.stack([torch.ones_like(det), torch.ones_like(det), det], -1)  # (..., 3)
    return ((U * sign[..., None, :]) @ Vh).to(rotations.dtype)


__all__ = [
    "angular_error_deg", "chordal_mean", "axis_angle_to_matrix", "matrix_to_axis_angle", "matrix_to_quaternion",
    "matrix_to_rotation_6d", "mirror_rotation", "quaternion_to_matrix", "random_rotations", "rot_z",
    "rotation_6d_to_matrix", "skew", "triangulate_depths", "weighted_svd_rotation",
]
