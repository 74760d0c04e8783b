"""The ``~/match_image`` picture: the query frame beside its best match, labelled."""

from __future__ import annotations

import cv2
import numpy as np


def match_image(query: np.ndarray, match: np.ndarray | None, best: dict,
                height: int = 240) -> np.ndarray:
    """Query and best match side by side, labelled with the entry and its distance."""
    def fit(img: np.ndarray) -> np.ndarray:
        width = max(1, round(img.shape[1] * height / img.shape[0]))
        return cv2.resize(img, (width, height), interpolation=cv2.INTER_AREA)
    left = fit(query)
    right = fit(match) if match is not None else np.full((height, left.shape[1], 3), 64, np.uint8)
    canvas = np.ascontiguousarray(np.hstack([left, right]))
    colour = (0, 220, 0) if best['accepted'] else (230, 60, 60)
    shown = best['distance'] if best['distance'] is not None else float('nan')
    text = f'entry {best["entry"]}  d={shown:.3f}  seq={best["sequence_score"]:.3f}'
    if match is None:
        text += ' (no image stored)'
    cv2.putText(canvas, 'query', (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2)
    cv2.putText(canvas, text, (left.shape[1] + 8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2)
    return canvas
