"""Decoding: raw image files (validated, normalised to 8-bit BGR) and stored shard samples."""

from __future__ import annotations

import json
import math
import struct

import cv2
import numpy as np

from model.parameters import PARAMS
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
    """Decode an image file's bytes to 8-bit BGR (H,W,3), turned upright by its EXIF orientation; grey, alpha and
    16-bit inputs are normalised (16-bit: the top 8 of the bits the image uses, so 12-bit data in a 16-bit PNG
    keeps its contrast).

    Raises RejectError naming the file when the bytes are not a complete image.
    """
    if data[:8] == PNG_SIGNATURE and PNG_END not in data[-16:]:
        raise RejectError("truncated_image", f"{source}: truncated PNG (no IEND chunk at the end)")
    if tiff_extra_samples(data) == UNASSOCIATED_ALPHA:
        raise RejectError("unsupported_image", f"{source}: a TIFF with an unassociated alpha channel (tag "
                                               "ExtraSamples 2, as PIL and tifffile write RGBA): OpenCV's reader "
                                               "multiplies the colours by it and narrows 16-bit grey to 8 bits; save "
                                               "the image without alpha")
    # ANYDEPTH | ANYCOLOR: 16-bit and grey as stored, like IMREAD_UNCHANGED, but turned upright by the EXIF
    # orientation tag (a phone's or a camera's portrait JPEG), which UNCHANGED ignores: read as stored, a turned
    # image is a 90-degree roll to the solver. The alpha channel, which they drop, is dropped below anyway.
    try:
        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_ANYCOLOR) if data else None
    except cv2.error as err:   # OpenCV refuses a header declaring more pixels than it decodes, rather than None
        if "CV_IO_MAX_IMAGE_PIXELS" in str(err):
            raise RejectError("image_too_large", f"{source}: its header declares more pixels than OpenCV decodes "
                                                 "(2^30, CV_IO_MAX_IMAGE_PIXELS)") from None
        image = None
    if image is None:
        raise RejectError("corrupt_image", f"{source}: not a decodable image ({len(data)} bytes)")
    if image.dtype == np.uint16:   # 10-, 12- and 14-bit sensors store their range in the low bits of 16
        bits = max(8, int(image.max()).bit_length())
        image = (image >> (bits - 8)).astype(np.uint8)
    elif image.dtype != np.uint8:
        raise RejectError("corrupt_image", f"{source}: unsupported pixel type {image.dtype}")
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image


UNASSOCIATED_ALPHA = 2   # TIFF ExtraSamples value of an alpha channel not premultiplied into the colours


def tiff_extra_samples(data: bytes) -> int | None:
    """The first value of a TIFF's ExtraSamples tag (338) in its first IFD (0 unspecified, 1 associated alpha,
    2 unassociated alpha), or None: no such tag, or not a readable TIFF header."""
    order = {b"II": "<", b"MM": ">"}.get(data[:2])
    if order is None or len(data) < 8 or struct.unpack(order + "H", data[2:4])[0] != 42:
        return None
    offset = struct.unpack(order + "I", data[4:8])[0]
    if offset + 2 > len(data):
        return None
    count = struct.unpack(order + "H", data[offset:offset + 2])[0]
    entries = data[offset + 2:offset + 2 + 12 * count]
    for i in range(0, len(entries) - 11, 12):
        if struct.unpack(order + "H", entries[i:i + 2])[0] == 338:
            return struct.unpack(order + "H", entries[i + 8:i + 10])[0]   # a SHORT: the value field's first two
    return None


def is_plain_rgb_png(data: bytes) -> bool:
    """True when the PNG is 8-bit RGB without alpha (IHDR bit depth 8, colour type 2): storable as it is."""
    return data[:8] == PNG_SIGNATURE and len(data) > 26 and data[24] == 8 and data[25] == 2


def encode_png(bgr: np.ndarray, compression: int) -> bytes:
    ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, compression])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


class SampleError(ValueError):
    """A stored shard sample that cannot be used; the message names the sample key and the member or field."""

    def __init__(self, key: str, field: str, reason: str):
        super().__init__(f"{key}: {field}: {reason}")
        self.key, self.field, self.reason = key, field, reason


# What a stored label may be (calib.json "params", SI units, pixels of the stored image): open intervals, wide
# enough for any real camera, narrow enough that no label outside them is anything but a broken file. The
# ingest's plausibility ranges (per dataset, configurable) are tighter; these are the reader's last line.
LABEL_LIMITS = {
    "fx": (0.0, 1e6), "fy": (0.0, 1e6),          # px, positive
    "px": (-1e6, 1e6), "py": (-1e6, 1e6),        # px
    "b": (0.0, 1e3),                             # m, positive
    "d": (0.0, 1e6),                             # px, positive: a reference point in front of the camera
    "tx": (-1e3, 1e3), "ty": (-1e3, 1e3), "tz": (-1e3, 1e3),   # m
    "pitch": (-math.pi / 2, math.pi / 2),        # rad: |θp| < 90°
}
PIXEL_LIMIT = 1e6       # |u|, |v| of a reference pixel, px
SIZE_LIMIT = 100_000    # image_size entries: integers in [1, SIZE_LIMIT]


def _shown(value) -> str:
    """A value as a reason quotes it: its repr, cut short (a damaged file can hold anything)."""
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def check_calib(calib, key: str) -> dict:
    """calib.json of one sample, checked where the readers use it: an object whose "params" has the ten labels
    finite and inside LABEL_LIMITS, "ref_pixels" a non-empty list of {u, v} (finite, |.| < PIXEL_LIMIT) and
    "image_size" two integers in [1, SIZE_LIMIT], "scale" two numbers in (0, SIZE_LIMIT] (the ingest's resize
    factors: the network ties fx to fy with them); "key", when given, the sample's. SampleError otherwise."""
    if not isinstance(calib, dict):
        raise SampleError(key, schema.CALIB, f"a JSON {type(calib).__name__}, not an object")
    if "key" in calib and calib["key"] != key:
        raise SampleError(key, f"{schema.CALIB} field 'key'", f"is {_shown(calib['key'])}, not the sample's")
    params = calib.get("params")
    if not isinstance(params, dict):
        raise SampleError(key, f"{schema.CALIB} field 'params'", "missing or not an object")
    for name in PARAMS:
        value, (low, high) = params.get(name), LABEL_LIMITS[name]
        if not _number(value):
            raise SampleError(key, f"{schema.CALIB} field 'params.{name}'", f"{_shown(value)} is not a finite number")
        if not low < value < high:
            raise SampleError(key, f"{schema.CALIB} field 'params.{name}'", f"{value!r} outside ({low:g}, {high:g})")
    refs = calib.get("ref_pixels")
    if not isinstance(refs, list) or not refs:
        raise SampleError(key, f"{schema.CALIB} field 'ref_pixels'", "missing or empty")
    for i, ref in enumerate(refs):
        for c in ("u", "v"):
            value = ref.get(c) if isinstance(ref, dict) else None
            if not (_number(value) and abs(value) < PIXEL_LIMIT):
                raise SampleError(key, f"{schema.CALIB} field 'ref_pixels[{i}].{c}'",
                                  f"{_shown(value)} is not a finite pixel coordinate")
    size = calib.get("image_size")
    if not (isinstance(size, list) and len(size) == 2
            and all(isinstance(n, int) and not isinstance(n, bool) and 1 <= n <= SIZE_LIMIT for n in size)):
        raise SampleError(key, f"{schema.CALIB} field 'image_size'", f"{_shown(size)} is not [width, height]")
    scale = calib.get("scale")
    if not (isinstance(scale, list) and len(scale) == 2 and all(_number(x) and 0 < x <= SIZE_LIMIT for x in scale)):
        raise SampleError(key, f"{schema.CALIB} field 'scale'", f"{_shown(scale)} is not [sx, sy], both positive")
    return calib


def read_calib(sample: dict) -> dict:
    """The checked calib.json of a shard sample (check_calib); SampleError naming the key and the field."""
    key = sample.get("__key__")
    if not isinstance(key, str):
        raise SampleError("?", "__key__", "the sample has no key")
    data = sample.get(schema.CALIB)
    if not isinstance(data, (bytes, str)):
        raise SampleError(key, schema.CALIB, "member missing")
    try:
        calib = json.loads(data)
    except (UnicodeDecodeError, ValueError, RecursionError) as err:   # JSONDecodeError is a ValueError
        raise SampleError(key, schema.CALIB, f"not valid JSON ({type(err).__name__}: {str(err)[:80]})") from None
    return check_calib(calib, key)


def decode_member_image(sample: dict, member: str, size: list) -> np.ndarray:
    """A stored image member to RGB uint8 (H,W,3) of the calib's [width, height]; SampleError otherwise."""
    key = sample["__key__"]
    data = sample.get(member)
    if not isinstance(data, bytes):
        raise SampleError(key, member, "member missing")
    try:
        bgr = decode_image(data, f"{key}.{member}")
    except RejectError as err:
        raise SampleError(key, member, err.reason) from None
    if [bgr.shape[1], bgr.shape[0]] != list(size):
        raise SampleError(key, member, f"{bgr.shape[1]}x{bgr.shape[0]}, calib.json's image_size is {size}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_sample(sample: dict, images: bool = True, disparity: bool = True) -> dict:
    """A shard sample (webdataset dict of bytes) to arrays: left/right RGB uint8 (H,W,3), calib dict, disp (H,W) float32.

    Disparity follows the Cityscapes encoding d = (p - 1) / 256, p = 0 invalid (NaN here). images / disparity:
    False skips decoding those members. SampleError (naming the key and the member or field) when calib.json
    fails check_calib or a member does not decode to the stored size.
    """
    calib = read_calib(sample)
    out = {"__key__": sample["__key__"], "calib": calib}
    for name, member in schema.IMAGE.items() if images else ():
        out[name] = decode_member_image(sample, member, calib["image_size"])
    if disparity and schema.DISP in sample:
        data = sample[schema.DISP]
        raw = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED) if isinstance(data, bytes) \
            and data else None
        if raw is None or raw.ndim != 2 or [raw.shape[1], raw.shape[0]] != list(calib["image_size"]):
            raise SampleError(sample["__key__"], schema.DISP, "not a single-channel PNG of the stored size")
        out["disp"] = schema.decode_disparity(raw)
    return out
