"""Image fields as bytes: cv2's JPEG/PNG encoding of RGB frames and back.

Both Zarr versions store these bytes and the statistics decode them, so they live here, below both.
"""
from __future__ import annotations

import cv2
import numpy as np

from schemas import CorruptShardError, FrameValueError


def encode_image(image: np.ndarray, codec: str, jpeg_quality: int = 90, png_compression: int = 3) -> bytes:
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)
    if codec == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    else:
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)])
    if not ok:
        raise FrameValueError(f"could not encode image as {codec}")
    return buf.tobytes()


def decode_image(data: bytes, shape: tuple[int, ...], out: np.ndarray | None = None) -> np.ndarray:
    """RGB pixels of encoded image bytes (bytes or a uint8 array; into `out` when given, saving a copy)."""
    if not len(data):  # an optional image never written
        if out is None:
            return np.zeros(shape, np.uint8)
        out[...] = 0
        return out
    bgr = cv2.imdecode(data if isinstance(data, np.ndarray) else np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.shape != tuple(shape):
        raise CorruptShardError(f"stored image does not decode to {tuple(shape)}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB, dst=out)
