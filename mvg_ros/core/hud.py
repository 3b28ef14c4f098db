"""Outlined text on an image (a HUD line readable on any background). Pure OpenCV.

The obvious way, ``cv2.putText`` twice (a thick black pass, then a thin white one at the same
origin, font and scale), does not keep the two together with OpenCV 5: its font renderer turns a
larger thickness into a bolder weight with wider glyph advances, so along a line of 50
characters the outline runs ahead of the text by some 14 px and reads as a second, shifted copy.
:func:`put_text_outlined` renders the glyphs once, as an anti-aliased coverage mask, and takes
the outline from that mask grown by ``outline_px`` in every direction, so text and outline come
from the same glyph positions.
"""

from __future__ import annotations

import cv2
import numpy as np
import numpy.typing as npt

__all__ = ['FONT', 'put_text_outlined', 'text_box']

FONT = cv2.FONT_HERSHEY_SIMPLEX


def text_box(text: str, scale: float, thickness: int = 1) -> tuple[int, int, int]:
    """(width, height above the baseline, depth below it) in pixels of ``text`` in :data:`FONT`."""
    (w, h), base = cv2.getTextSize(text, FONT, scale, thickness)
    return int(w), int(h), int(base)


def put_text_outlined(
    img: npt.NDArray[np.uint8],
    text: str,
    org: tuple[int, int],
    scale: float,
    colour: tuple[int, int, int] = (255, 255, 255),
    outline: tuple[int, int, int] = (0, 0, 0),
    thickness: int = 1,
    outline_px: int = 1,
) -> npt.NDArray[np.uint8]:
    """Draw ``text`` (baseline-left corner at ``org``) in ``colour`` with an ``outline`` around it, in place.

    ``img``: uint8 (H, W, 3) (bgr or rgb as the colours are given) or (H, W) (the colours' first
    value). The outline is the text's coverage dilated by ``outline_px`` (an ellipse), blended
    under the text; both anti-aliased. Returns ``img``.
    """
    w, h, base = text_box(text, scale, thickness)
    pad = outline_px + thickness + 2
    x0, y0 = max(org[0] - pad, 0), max(org[1] - h - pad, 0)
    x1, y1 = min(org[0] + w + pad, img.shape[1]), min(org[1] + base + pad, img.shape[0])
    if x1 <= x0 or y1 <= y0:
        return img
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.putText(mask, text, (org[0] - x0, org[1] - y0), FONT, scale, 255, thickness, cv2.LINE_AA)
    size = 2 * outline_px + 1
    grown = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size)))
    roi = img[y0:y1, x0:x1].astype(np.float32)
    a_text = mask.astype(np.float32) / 255.0
    a_out = grown.astype(np.float32) / 255.0
    if roi.ndim == 3:
        a_text, a_out = a_text[..., None], a_out[..., None]
        fg = np.asarray(colour, np.float32)[: roi.shape[2]]
        bg = np.asarray(outline, np.float32)[: roi.shape[2]]
    else:
        fg = np.asarray(colour[:1], np.float32)
        bg = np.asarray(outline[:1], np.float32)
    roi = roi * (1.0 - a_out) + bg * a_out
    roi = roi * (1.0 - a_text) + fg * a_text
    img[y0:y1, x0:x1] = np.clip(np.rint(roi), 0, 255).astype(np.uint8)
    return img
