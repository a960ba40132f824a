"""Pose drawn on an image: the world axes as a camera sees them, as arrows from the centre.

Used by ``sacpose.predict`` (the overlay PNG) and the pipeline's report (qualitative figures).
"""
from __future__ import annotations

import cv2
import numpy as np

AXIS_COLOURS = ((255, 60, 60), (60, 220, 60), (80, 120, 255))  # RGB: x red, y green, z blue


def draw_axes(image: np.ndarray, R: np.ndarray, colours=AXIS_COLOURS, thickness: int = 2,
              labels: bool = False) -> np.ndarray:
    """Draw the world axes as camera ``R`` (3, 3; world-to-camera, OpenCV axes) sees them, in place.

    ``image`` (S, S, 3) uint8 RGB, contiguous. ``colours``: one RGB for all three axes, or one
    per axis. Column i of R is world axis i in camera coordinates (x right, y down); its arrow
    runs from the image centre over 0.3 of the side. ``labels`` writes x, y, z at the tips.
    """
    size = image.shape[0]
    per_axis = colours if isinstance(colours[0], (tuple, list)) else (colours,) * 3
    centre = np.array([size / 2, size / 2])
    for i, (name, colour) in enumerate(zip("xyz", per_axis)):
        tip = centre + np.asarray(R)[:2, i] * size * 0.3
        cv2.arrowedLine(image, tuple(int(v) for v in centre), tuple(int(v) for v in tip), colour, thickness,
                        tipLength=0.15, line_type=cv2.LINE_AA)
        if labels:
            cv2.putText(image, name, tuple(int(v) for v in tip + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1,
                        cv2.LINE_AA)
    return image
