"""A contact sheet: views and their masks side by side, one object per row, for people to look at."""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

LABEL_PX = 18


def _thumb(image: np.ndarray, size: int) -> np.ndarray:
    if image.shape[0] == size:
        return image
    return cv2.resize(image, (size, size), interpolation=cv2.INTER_AREA)


def contact_sheet(rows: Sequence[tuple[str, Sequence[tuple[np.ndarray, np.ndarray]]]], thumb: int = 128,
                  gap: int = 4) -> np.ndarray:
    """RGB image (H, W, 3) uint8: per row a label, then for each view its RGB and its mask.

    ``rows`` is ``[(label, [(rgb (H, W, 3) uint8, mask (H, W) bool), ...]), ...]``. The
    mask is drawn white on dark blue so an all-black object is still visibly masked.
    """
    columns = max((len(views) for _, views in rows), default=0)
    if not rows or columns == 0:
        raise ValueError("contact_sheet: nothing to show")
    cell = 2 * thumb + gap
    width = columns * cell + (columns + 1) * gap
    height = len(rows) * (thumb + LABEL_PX + gap) + gap
    sheet = np.full((height, width, 3), 40, np.uint8)
    for r, (label, views) in enumerate(rows):
        y = gap + r * (thumb + LABEL_PX + gap)
        cv2.putText(sheet, label, (gap, y + LABEL_PX - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (230, 230, 230), 1,
                    cv2.LINE_AA)
        y += LABEL_PX
        for c, (rgb, mask) in enumerate(views):
            x = gap + c * (cell + gap)
            sheet[y:y + thumb, x:x + thumb] = _thumb(rgb, thumb)
            shown = np.where(mask[..., None], np.uint8(255), np.array([20, 30, 90], np.uint8))
            sheet[y:y + thumb, x + thumb + gap:x + cell] = _thumb(shown.astype(np.uint8), thumb)
    return sheet
