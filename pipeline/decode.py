"""Decoding: raw image files (validated, normalised to 8-bit BGR) and stored shard samples."""

from __future__ import annotations

import json

import cv2
import numpy as np

from pipeline.shards import schema

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_END = b"IEND\xaeB`\x82"


class RejectError(Exception):
    """An input that cannot become a sample; `kind` is a short machine-readable class of the reason."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


def decode_image(data: bytes, source: str) -> np.ndarray:
    """Decode an image file's bytes to 8-bit BGR (H,W,3); grey, alpha and 16-bit inputs are normalised.

    Raises RejectError naming the file when the bytes are not a complete image.
    """
    if data[:8] == PNG_SIGNATURE and PNG_END not in data[-16:]:
        raise RejectError("truncated_image", f"{source}: truncated PNG (no IEND chunk at the end)")
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if data else None
    if image is None:
        raise RejectError("corrupt_image", f"{source}: not a decodable image ({len(data)} bytes)")
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise RejectError("corrupt_image", f"{source}: unsupported pixel type {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


def is_plain_rgb_png(data: bytes) -> bool:
    """True when the PNG is 8-bit RGB without alpha (IHDR bit depth 8, colour type 2): storable as it is."""
    return data[:8] == PNG_SIGNATURE and len(data) > 26 and data[24] == 8 and data[25] == 2


def encode_png(bgr: np.ndarray, compression: int) -> bytes:
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_sample(sample: dict, images: bool = True, disparity: bool = True) -> dict:
    """A shard sample (webdataset dict of bytes) to arrays: left/right RGB uint8 (H,W,3), calib dict, disp (H,W) float32.

    Disparity follows the Cityscapes encoding d = (p - 1) / 256, p = 0 invalid (NaN here). images / disparity:
    False skips decoding those members.
    """
    out = {"__key__": sample["__key__"], "calib": json.loads(sample[schema.CALIB])}
    for name, member in schema.IMAGE.items() if images else ():
        bgr = cv2.imdecode(np.frombuffer(sample[member], np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError(f"{sample['__key__']}: {member} does not decode")
        out[name] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    if disparity and schema.DISP in sample:
        out["disp"] = schema.decode_disparity(cv2.imdecode(np.frombuffer(sample[schema.DISP], np.uint8),
                                                           cv2.IMREAD_UNCHANGED))
    return out
