"""Observation images as the dataset stores them (JPEG bytes) and as the models read them (RGB).

Shared by the data build, the planner's processor, Stage II's flip, inference and the
annotation tools, so that `data/` and `models/` need not import each other for it.
"""

from __future__ import annotations

import cv2
import numpy as np


def encode_jpeg(image: np.ndarray, quality: int) -> bytes:
    """RGB uint8 (H, W, 3) -> JPEG bytes."""
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return data.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG (or PNG) bytes -> RGB uint8 (H, W, 3); undecodable bytes are a ValueError naming the size."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"undecodable JPEG image ({len(data)} bytes)")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def as_rgb(image) -> np.ndarray:
    """A window's `image_jpeg` (bytes) or an already decoded RGB array -> RGB uint8 array."""
    return decode_jpeg(image) if isinstance(image, (bytes, bytearray)) else np.asarray(image)
