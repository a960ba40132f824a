"""What an image goes through before the model sees it: pure functions on arrays.

Shared by the training loader and a future ``predict``: crop the square box around the
object mask, aspect-preserving resize and pad to ``image_size``, optionally turn the image
in-plane (folding the turn into R) and paste a background behind the mask, then convert
to float tensors in [0, 1], or keep uint8 (``uint8=True``, what the loader hands over: a
quarter of the bytes through worker queues, collate and host-to-device copies; the model
converts with :func:`image_to_float` on its own device).

Pixel convention and the affines between image coordinates: :mod:`sacpose.image_geometry`
(the turn, the square box around the mask, the resampling), which this module composes.

In-plane rotation: turning an image counter-clockwise on screen by ``theta`` about the
principal point gives exactly the image of the camera ``R' = Rz(-theta) @ R`` (the image
y axis points down, so counter-clockwise on screen is the negative turn about the optical
axis z). :func:`fold_inplane` applies it; ``tests/test_preprocess.py`` checks it by
projecting a marker. The crop is computed *after* the turn, around the turned mask, so
the object is never cut by the turn.

Nothing here imports ``pipeline`` or ``render``.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch

from .image_geometry import crop_transform, mask_outline, turn_image, warp


__all__ = [
    "CanonicalTurn", "fold_inplane", "canonical_turn_deg", "canonical_turn_strength", "unfold_turns",
    "composite", "to_tensor", "prepare_view", "image_to_float", "mask_to_float", "patch_surface_points",
]


# --- rotations --------------------------------------------------------------------------------

CANONICAL_MAX_SIDE = 128  # an object box larger than this (a photo) is shrunk to it before its gradients are read


def _shading_gradient(rgba: np.ndarray, caller: str, magnitude: bool = False) -> tuple[float, float, float]:
    """(gu, gv): the mean luminance gradient over the object's interior, and (``magnitude``) the mean
    gradient length (else 0).

    Luminance = mean of RGB; gradients by 3x3 Scharr (the most nearly isotropic 3x3 derivative); the interior
    is where the object covers the whole pixel (alpha >= 250) eroded by one pixel, so the step from the
    object to its background, or a resampled rim blending the two, never counts. An object box whose longer
    side exceeds CANONICAL_MAX_SIDE is shrunk to it first, so a photo is read at a render's scale.
    """
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"{caller}: rgba must be (H, W, 4), got {rgba.shape}")
    x, y, w, h = cv2.boundingRect((np.ascontiguousarray(rgba[..., 3]) >= 128).view(np.uint8))
    if w == 0 or h == 0:
        return 0.0, 0.0, 0.0
    # the mask's box with a pixel of margin: the derivatives then need no border
    x0, y0 = max(x - 1, 0), max(y - 1, 0)
    box = rgba[y0:min(y + h + 1, rgba.shape[0]), x0:min(x + w + 1, rgba.shape[1])]
    side = max(box.shape[:2])
    if side > CANONICAL_MAX_SIDE:
        scale = CANONICAL_MAX_SIDE / side
        size = (max(1, round(box.shape[1] * scale)), max(1, round(box.shape[0] * scale)))
        box = cv2.resize(box, size, interpolation=cv2.INTER_AREA)
    # where the object covers the whole pixel: a resampled image's rim blends the object with its background
    solid = (np.ascontiguousarray(box[..., 3]) >= 250).view(np.uint8)
    interior = cv2.erode(solid, np.ones((3, 3), np.uint8), borderValue=0)  # (h, w) 0/1
    count = cv2.countNonZero(interior)
    if count == 0:
        return 0.0, 0.0, 0.0
    # the derivative of the mean of RGB is the mean of the channels' derivatives; a channel's Scharr is at most
    # 16 * 255 in size, so the sum of three fits int16 exactly
    channels = cv2.split(box)[:3]
    gu = cv2.add(cv2.add(*(cv2.Scharr(c, cv2.CV_16S, 1, 0) for c in channels[:2])), cv2.Scharr(channels[2], cv2.CV_16S, 1, 0))
    gv = cv2.add(cv2.add(*(cv2.Scharr(c, cv2.CV_16S, 0, 1) for c in channels[:2])), cv2.Scharr(channels[2], cv2.CV_16S, 0, 1))
    mean_u, mean_v = cv2.mean(gu, mask=interior)[0] / 3.0, cv2.mean(gv, mask=interior)[0] / 3.0
    length = 0.0
    if magnitude:
        length = cv2.mean(cv2.magnitude(gu.astype(np.float32), gv.astype(np.float32)), mask=interior)[0] / 3.0
    return float(mean_u), float(mean_v), length


CANONICAL_MIN_STRENGTH = 0.05  # below: the shading barely says which side is bright, the turn is a guess


def canonical_turn_strength(rgba: np.ndarray) -> float:
    """How clearly the shading fixes the canonical turn, in [0, 1]: the length of the mean luminance
    gradient over the mean gradient length (1: every gradient points the same way; 0: flat, or no
    side brighter than another).

    Renders lit from one side (the default: light from above) score well above
    CANONICAL_MIN_STRENGTH; an object lit evenly or from the camera, or a flat-coloured photo,
    falls below it, and its canonical turn is close to arbitrary (``sacpose.predict`` warns).
    """
    gu, gv, magnitude = _shading_gradient(rgba, "canonical_turn_strength", magnitude=True)
    return float(np.hypot(gu, gv) / magnitude) if magnitude > 0 else 0.0


def canonical_turn_deg(rgba: np.ndarray) -> float:
    """Counter-clockwise on-screen turn (degrees) that puts an object in its canonical in-plane pose.

    Canonical: the object's mean luminance gradient (its shading, towards the bright side) points
    straight down. ``rgba`` (H, W, 4) uint8, luminance = mean of RGB over the object's interior (alpha
    >= 128, eroded by a pixel). The gradient turns with the image, so for any turn theta ``theta +
    canonical_turn_deg(turned) == canonical_turn_deg(rgba)`` (mod 360, up to resampling): an in-plane
    turn of the input is undone, and what is left of the relative in-plane rotation is what the two
    views' shading disagrees on. It relies on light from one side making the same side bright in both
    views (the ``canonical`` baseline of ``pipeline.stages.evaluate`` measures what it recovers). The
    mean gradient replaced the intensity centroid's offset from the mask centroid (ORB's orientation),
    which the outline biases: it left the turns of two views half a turn apart on 16 % of the plain
    test pairs against 10 % (docs/probes.md, twenty-ninth stop). Empty or flat object: 0.
    """
    gu, gv, _ = _shading_gradient(rgba, "canonical_turn_deg")
    if gu * gu + gv * gv < 1e-12:
        return 0.0
    # turning by theta maps a direction at angle phi (from +u towards +v) to phi - theta; want +v
    theta = np.degrees(np.arctan2(gv, gu)) - 90.0
    return float((theta + 180.0) % 360.0 - 180.0)


@dataclass(frozen=True)
class CanonicalTurn:
    """``model.canonical_inplane`` as one transform, the same for training, evaluation and predict.

    Each input image is measured as it is given (:func:`canonical_turn_deg` of the image the
    model would be handed, not of some other frame of it), turned by that much before the
    model sees it (its R folds the turn: :func:`fold_inplane`), and the model's dR between the
    turned images is unfolded back to the images as given (:func:`unfold_turns`).
    ``enabled=False`` (a model without the canonical turn): no turn, dR unchanged.
    """

    enabled: bool = True

    def turn_deg(self, rgba: np.ndarray) -> float:
        """The counter-clockwise turn (deg) this transform gives the image ``rgba`` (H, W, 4) uint8."""
        return canonical_turn_deg(rgba) if self.enabled else 0.0

    def unfold(self, dR: np.ndarray, query_turn_deg: float, ref_turn_deg: float) -> np.ndarray:
        """dR (3, 3) between the turned images -> dR between the images as given."""
        return unfold_turns(dR, query_turn_deg, ref_turn_deg)


def unfold_turns(dR: np.ndarray, query_turn_deg: float, ref_turn_deg: float) -> np.ndarray:
    """dR between turned images -> dR between the images before the turns (inverse of folding both).

    Folding gives R' = Rz(-t) R per image, so dR' = Rz(-t_ref) dR Rz(t_query) and
    dR = Rz(t_ref) dR' Rz(-t_query).
    """
    return _rz(ref_turn_deg) @ np.asarray(dR, dtype=np.float64) @ _rz(-query_turn_deg)


def _rz(theta_deg: float) -> np.ndarray:
    """:func:`sacpose.geometry.rot_z` of ``theta_deg`` degrees as a (3, 3) float64 array, in numpy:
    the loader builds four a pair, and a torch call per 3x3 was 6 % of its time."""
    t = np.deg2rad(theta_deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def fold_inplane(R: np.ndarray, theta_deg: float) -> np.ndarray:
    """World-to-camera R (3, 3) of the image turned counter-clockwise on screen by theta.

    ``R' = Rz(-theta) @ R``: a camera point (x, y, z) of the turned image is
    (c x + s y, -s x + c y, z), the same map :func:`sacpose.image_geometry.rotation_about` applies to pixels.
    """
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"fold_inplane: R must have shape (3, 3), got {R.shape}")
    return _rz(-theta_deg) @ R


def composite(rgba: np.ndarray, background: np.ndarray | None = None,
              uint8: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(image (3, S, S) float32 in [0, 1], alpha (S, S) uint8) of ``rgba`` (S, S, 4) uint8 over ``background``.

    ``uint8=True``: the image stays (3, S, S) uint8 in 0..255.

    The RGB is the render over black, so at the soft mask edge it is already colour times
    coverage (premultiplied): out = rgb + (1 - alpha) * background (S, S, 3) uint8, rounded
    to uint8 steps and saturated. No background: rgb. Works plane by plane on contiguous
    uint8 arrays (OpenCV and numpy are several times slower on strided channel views).
    """
    if rgba.ndim != 3 or rgba.shape[2] != 4:
        raise ValueError(f"composite: rgba must be (S, S, 4), got {rgba.shape}")
    *planes, alpha = cv2.split(rgba)
    if background is not None:
        inverse = 255 - alpha  # (S, S)
        planes = [cv2.add(p, cv2.multiply(b, inverse, scale=1 / 255)) for p, b in zip(planes, cv2.split(background))]
    if uint8:
        return np.stack(planes), alpha  # (3, S, S)
    out = np.empty((3,) + rgba.shape[:2], dtype=np.float32)  # (3, S, S)
    for channel, plane in enumerate(planes):
        np.multiply(plane, np.float32(1 / 255), out=out[channel])
    return out, alpha


def to_tensor(array: np.ndarray, uint8: bool = False) -> torch.Tensor:
    """A float32 (C, H, W) array as a torch tensor (no copy); (H, W) uint8 masks become {0, 1} (1, H, W),
    float32 or, with ``uint8=True``, uint8."""
    if array.dtype == np.uint8:  # a mask
        if array.ndim != 2:
            raise ValueError(f"to_tensor: a uint8 mask must have shape (H, W), got {array.shape}")
        return torch.from_numpy((array >= 128).astype(np.uint8 if uint8 else np.float32)[None])
    return torch.from_numpy(np.ascontiguousarray(array, dtype=np.float32))


def prepare_view(rgba: np.ndarray, out_size: int, image_size: int | None = None, theta_deg: float = 0.0,
                 background: np.ndarray | None = None, offset: tuple[float, float] = (0.0, 0.0),
                 principal_point: tuple[float, float] | None = None, outline: np.ndarray | None = None,
                 uint8: bool = False) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """One view as the model sees it: (image (3, S, S) float32 [0, 1], mask (1, S, S) {0, 1}, transform).

    ``uint8=True``: image (3, S, S) uint8 0..255 and mask (1, S, S) uint8 {0, 1}; the model
    takes either (:func:`image_to_float`).

    ``rgba`` (H, W, 4) uint8: the render over black with the mask (255 = object) as alpha,
    either the full image or its crop whose pixel (0, 0) is at ``offset`` in an image of
    side ``image_size`` (default: ``rgba`` is the full square image). ``theta_deg`` turns
    the view counter-clockwise on screen about ``principal_point`` (default the image
    centre; use :func:`fold_inplane` for its R);
    ``background`` (S, S, 3) uint8 is pasted behind the mask. ``outline`` (N, 2), in
    full-image coordinates, is the alpha's :func:`mask_outline` when the caller has it
    precomputed. ``transform`` (3, 3) maps full-image coordinates to output coordinates.
    """
    if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
        raise ValueError(f"prepare_view: rgba must be (H, W, 4) uint8, got {rgba.shape} {rgba.dtype}")
    if image_size is None:
        if rgba.shape[0] != rgba.shape[1]:
            raise ValueError(f"prepare_view: a full image must be square, got {rgba.shape[:2]}")
        image_size = rgba.shape[0]
    if outline is None:
        outline = mask_outline(rgba[..., 3], offset)
    transform = crop_transform(outline, out_size, image_size, theta_deg, principal_point)
    if background is not None and background.shape != (out_size, out_size, 3):
        raise ValueError(f"prepare_view: background must be ({out_size}, {out_size}, 3), got {background.shape}")
    image, alpha = composite(warp(rgba, transform, out_size, offset), background, uint8)
    return torch.from_numpy(image), to_tensor(alpha, uint8), transform


def image_to_float(images: torch.Tensor) -> torch.Tensor:
    """uint8 images (..., 3, S, S) in 0..255 -> float32 in [0, 1]; float images pass through unchanged."""
    return images.float().mul_(1 / 255) if images.dtype == torch.uint8 else images


def mask_to_float(masks: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """{0, 1} masks of any dtype -> the floating dtype of ``like``."""
    return masks.to(like.dtype)


# --- rendered geometry as training targets ------------------------------------------------------

def patch_surface_points(depth: np.ndarray, offset: tuple[float, float], K: np.ndarray, R: np.ndarray,
                         cam_pos: np.ndarray, transform: np.ndarray, theta_deg: float, out_size: int,
                         grid: int, samples_per_side: int = 4, min_coverage: float = 0.25
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Object-centred surface points of the model input's patches: (points (grid^2, 3), weight (grid^2,)).

    ``depth`` (h, w) float32 camera-frame z (0 = background) of the render crop whose pixel
    (0, 0) lies at ``offset``; ``K``, ``R`` (world to camera, OpenCV) and ``cam_pos`` of the
    render; ``transform`` the full-image -> input affine of :func:`prepare_view` and
    ``theta_deg`` the in-plane turn it applied. Sample points of the input (``samples_per_side``^2
    evenly spaced per patch) are traced back to the render (nearest pixel), lifted to the camera
    frame with their depth, moved to the object's centre (the world origin, at ``-R @ cam_pos``
    in the camera) and turned with the image (``Rz(-theta)``, as :func:`fold_inplane` turns R):
    the result is R' X_world, so the same surface point seen from another view is dR' times it.
    Per patch (row-major, as the model's tokens) the mean over its samples on the object;
    weight = the patch's object fraction, 0 below ``min_coverage``.
    """
    patch = out_size / grid
    n = max(1, min(samples_per_side, int(patch)))
    offsets = (np.arange(n) + 0.5) * (patch / n)  # sample centres within a patch
    centres = (np.arange(grid)[:, None] * patch + offsets[None]).reshape(-1)  # (grid n,) input coordinates
    uu, vv = np.meshgrid(centres, centres)  # (G n, G n)
    # input -> full image: the 2x2 inverse in closed form (np.linalg.inv costs milliseconds a call
    # through LAPACK on a busy machine, and this runs twice per pair)
    (a, b, tx), (c, d, ty) = transform[0], transform[1]
    det = a * d - b * c
    du, dv = uu - tx, vv - ty
    u = (d * du - b * dv) / det
    v = (-c * du + a * dv) / det
    col = np.floor(u - offset[0]).astype(np.int64)
    row = np.floor(v - offset[1]).astype(np.int64)
    inside = (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
    z = np.zeros(u.shape)
    z[inside] = depth[row[inside], col[inside]]
    valid = z > 0  # (G n, G n)
    (fx, skew, cx), (_, fy, cy) = K[0], K[1]  # pinhole K: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]
    y = (v - cy) / fy
    rays = np.stack([(u - cx - skew * y) / fx, y, np.ones_like(u)], axis=-1)  # (G n, G n, 3) K^-1 [u, v, 1]
    camera = rays * z[..., None] + (np.asarray(R) @ np.asarray(cam_pos, dtype=np.float64))  # minus the centre -R c
    turned = camera @ _rz(-theta_deg).T  # R' X_world
    cells = valid.reshape(grid, n, grid, n).sum(axis=(1, 3)).reshape(-1)  # (G^2,) samples on the object
    sums = (turned * valid[..., None]).reshape(grid, n, grid, n, 3).sum(axis=(1, 3)).reshape(-1, 3)
    points = sums / np.maximum(cells, 1)[:, None]
    coverage = cells / float(n * n)
    weight = np.where(coverage >= min_coverage, coverage, 0.0)
    return points.astype(np.float32), weight.astype(np.float32)
