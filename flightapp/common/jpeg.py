"""JPEG, the one image codec of the logs, the wire and the monitor (OpenCV's, RGB in and out)."""

from __future__ import annotations

import cv2
import numpy as np


def encode_jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    """Encode an RGB (HxWx3) or grayscale (HxW) uint8 image as JPEG bytes."""
    img = np.asarray(rgb)
    if img.dtype != np.uint8:
        raise ValueError(f"encode_jpeg expects uint8 pixels, got {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)  # cv2 encodes BGR
    elif img.ndim != 2:
        raise ValueError(f"encode_jpeg expects HxWx3 RGB or HxW gray, got shape {img.shape}")
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes | np.ndarray) -> np.ndarray | None:
    """Decode JPEG bytes to an RGB (HxWx3) uint8 image, or None if they do not decode."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
