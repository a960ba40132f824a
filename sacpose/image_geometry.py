"""Image geometry of the model input: the in-plane turn, the square box around the object mask,
and resampling through them. Pure numpy/OpenCV functions on arrays (no torch), so the pipeline's
render stage and its workers, which import the pair-shard format (its crop boxes come from here),
start without importing torch.

Pixel convention (docs/protocol.md): continuous image coordinates ``(u, v)`` with pixel
``(row i, column j)`` covering ``[j, j+1) x [i, i+1)``; its centre is ``(j+0.5, i+0.5)`` and
the principal point of a square image of side W is ``(W/2, W/2)``. All affines here are
3x3 homogeneous maps between such coordinates; :func:`warp` converts them to OpenCV's
integer-centred convention.

Nothing here imports ``pipeline`` or ``render``.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["rotation_about", "turn_image", "mask_outline", "square_box", "box_to_output", "crop_transform", "warp"]


# --- the in-plane turn ----------------------------------------------------------------------------

def rotation_about(theta_deg: float, center: tuple[float, float]) -> np.ndarray:
    """(3, 3) affine turning image points counter-clockwise on screen by theta about ``center``.

    Same as ``cv2.getRotationMatrix2D(center, theta, 1)`` (in continuous coordinates):
    ``[du', dv'] = [[c, s], [-s, c]] @ [du, dv]``; (1, 0) goes to (0, -1), i.e. up, at 90 deg.
    """
    t = np.deg2rad(theta_deg)
    c, s = np.cos(t), np.sin(t)
    cx, cy = center
    return np.array([[c, s, (1 - c) * cx - s * cy],
                     [-s, c, s * cx + (1 - c) * cy],
                     [0.0, 0.0, 1.0]])


def turn_image(image: np.ndarray, theta_deg: float, centre: tuple[float, float]) -> np.ndarray:
    """``image`` (H, W[, C]) uint8 turned counter-clockwise on screen by ``theta_deg`` about ``centre``.

    On a square canvas that holds all of the turned image (placed anywhere: only its content
    matters to :func:`sacpose.preprocess.canonical_turn_deg`): what a camera rolled by theta would have recorded,
    resampled once (bilinear), as :func:`warp` resamples.
    """
    h, w = image.shape[:2]
    turn = rotation_about(theta_deg, centre)
    corners = np.array([[0.0, 0.0, 1.0], [w, 0.0, 1.0], [0.0, h, 1.0], [w, h, 1.0]]) @ turn.T  # (4, 3)
    lo, hi = np.floor(corners[:, :2].min(axis=0)), np.ceil(corners[:, :2].max(axis=0))
    shift = np.array([[1.0, 0.0, -lo[0]], [0.0, 1.0, -lo[1]], [0.0, 0.0, 1.0]])
    return warp(image, shift @ turn, int((hi - lo).max()))


# --- the square box around the mask -------------------------------------------------------------

_CORNERS = np.array([[0, 0], [1, 0], [0, 1], [1, 1]], dtype=np.float32)


def mask_outline(mask: np.ndarray, offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Convex hull (N, 2) float64 of the mask's pixels, as pixel *corners*, in image coordinates.

    ``mask`` (H, W) is bool or uint8 (non-zero = object). The hull of the pixel squares
    (not of their centres) makes the box of an unturned mask exactly its pixel bounding box,
    and the box of any turned mask the bounding box of the turned hull. Empty mask: (0, 2).
    ``offset`` (u, v) is added: where pixel (0, 0) of ``mask`` sits in the full image.
    """
    mask = np.ascontiguousarray(mask, dtype=np.uint8) if mask.dtype != np.uint8 else mask
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return np.zeros((0, 2))
    centres = cv2.convexHull(np.concatenate(contours)).reshape(-1, 1, 2).astype(np.float32)  # (N, 1, 2)
    corners = (centres + _CORNERS[None]).reshape(-1, 1, 2)  # (4N, 1, 2): each pixel's square
    hull = cv2.convexHull(corners).reshape(-1, 2).astype(np.float64)
    return hull + np.asarray(offset, dtype=np.float64)


def square_box(points: np.ndarray) -> tuple[float, float, float]:
    """(centre u, centre v, side) of the square box centred on the bounding box of ``points`` (N, 2)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = (lo + hi) / 2
    return float(centre[0]), float(centre[1]), float(max(hi[0] - lo[0], hi[1] - lo[1], 1.0))


def box_to_output(box: tuple[float, float, float], out_size: int) -> np.ndarray:
    """(3, 3) affine from image coordinates to the ``out_size`` square: box centre to the middle,
    box side to ``out_size`` (one scale for both axes: aspect preserved, the short side padded)."""
    cu, cv, side = box
    s = out_size / side
    return np.array([[s, 0.0, out_size / 2 - s * cu], [0.0, s, out_size / 2 - s * cv], [0.0, 0.0, 1.0]])


def crop_transform(outline: np.ndarray, out_size: int, image_size: int, theta_deg: float = 0.0,
                   principal_point: tuple[float, float] | None = None) -> np.ndarray:
    """(3, 3) affine from full-image coordinates to the model input of one view.

    First the in-plane turn by ``theta_deg`` about the principal point (default the image
    centre (image_size/2, image_size/2), the protocol's K), then the square box around the
    *turned* mask outline (N, 2) scaled to ``out_size``. An empty outline boxes the whole
    (turned) image.
    """
    centre = (image_size / 2.0, image_size / 2.0) if principal_point is None else principal_point
    turn = rotation_about(theta_deg, centre)
    if len(outline) == 0:
        corners = np.array([[0.0, 0.0], [image_size, 0.0], [0.0, image_size], [image_size, image_size]])
        box = square_box(corners @ turn[:2, :2].T + turn[:2, 2])
    else:
        turned = outline @ turn[:2, :2].T + turn[:2, 2]  # (N, 2)
        box = square_box(turned)
    return box_to_output(box, out_size) @ turn


# --- pixels ---------------------------------------------------------------------------------

def warp(image: np.ndarray, transform: np.ndarray, out_size: int,
         offset: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """Resample ``image`` (H, W[, C]) uint8 through ``transform`` (3, 3) to (out_size, out_size[, C]).

    ``offset`` (u, v) is where the array's pixel (0, 0) lies in the coordinates ``transform``
    expects: a view stored as its object's bounding-box crop is warped as if it were the full
    image. Outside the array everything is 0 (black, no object), which is what the full
    render holds there. Bilinear; the mask channel comes out soft at the edges.
    """
    shift = np.array([[1.0, 0.0, offset[0]], [0.0, 1.0, offset[1]], [0.0, 0.0, 1.0]])
    # OpenCV puts pixel centres on integers: move from/to our +0.5 convention.
    to_cv = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    from_cv = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    matrix = (to_cv @ transform @ shift @ from_cv)[:2]
    return cv2.warpAffine(image, matrix, (out_size, out_size), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)
