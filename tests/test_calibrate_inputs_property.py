"""What `pipeline calibrate` does with the images a user gives it, over generated image files and folders of pairs.

The cheap layers get many cases: decode_image (pipeline/decode.py) on files of every size from 1x1 to 64 px, uint8 /
uint16 / float32, 1-4 channels, PNG / JPEG / TIFF / BMP, blank or constant, truncated or damaged; JPEGs whose EXIF
orientation tag (an APP1 segment built here by hand) says they were taken turned; calibrate's read_image and
check_pair on generated pairs; find_pairs on generated folder trees (names with spaces, unicode, case, names that
collide after the sanitising). The whole command, calibrate.main, gets fewer cases: small folders of good and bad
pairs. Properties: nothing but RejectError leaves the decoder, and its reason names the file; a file the decoder
accepts is the stored image in 8-bit BGR, turned upright by its orientation tag; calibrate never raises and exits
0, 1 or 2; a bad image is a reject whose reason names it; rejects.json never lists a pair whose calibration.json is
in the output folder; every pair of a folder is calibrated or rejected, each into a folder of its own; no input file
is changed or deleted.

Each test's docstring names the breaks of the code it guards that were made (the function's source edited in memory,
in a throwaway run) to see it fail. The tests marked xfail(strict=True) are findings on the current code: their
reason says what fails, and their @example is the minimal failing case hypothesis found (they run without the
shrinking phase, so they fail at once). Three properties failed on 3e58ce2 and were fixed while this file was
written (c449c45, b22aedc: a huge header's cv2.error, names that meet after the sanitising, a rejected pair's old
calibration.json); their tests keep the failing case as an @example."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import re
import struct
import tempfile
import zlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import tifffile
from hypothesis import HealthCheck, Phase, assume, event, example, given, settings, strategies as st
from PIL import Image

from pipeline import calibrate
from pipeline.decode import RejectError, decode_image

SETTINGS = dict(deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.data_too_large])
CHEAP = settings(max_examples=180, **SETTINGS)
FULL = settings(max_examples=30, **SETTINGS)               # calibrate.main: about 0.3-1 s a calibrated pair
FINDING = settings(max_examples=20, phases=[Phase.explicit, Phase.generate], **SETTINGS)   # xfail: no shrinking
CONFIG = calibrate.make_config({})
DECODE_KINDS = {"truncated_image", "corrupt_image", "image_too_large", "unsupported_image"}
# docs/calibrate.md, "Inputs that cannot be calibrated": the reject kinds
PAIR_KINDS = DECODE_KINDS | {"unreadable_image", "size_mismatch", "blank_image", "identical_images", "output_is_input",
                             "no_geometric_fit", "unusable_input", "no_right_image"}
EXIT_STATUSES = {0, 1, 2}
FORMATS = {"png": ".png", "jpeg": ".jpg", "tiff": ".tif", "bmp": ".bmp"}
LOSSLESS = ("png", "tiff", "bmp")


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    """One folder for the module; each example makes (and removes) its own folder inside it."""
    return tmp_path_factory.mktemp("calibrate_inputs")


# --- image files --------------------------------------------------------------------------------------------------

def make_array(h: int, w: int, channels: int, dtype: str, content: str, seed: int) -> np.ndarray:
    """An (h, w) or (h, w, channels) array of dtype: noise, a gradient, one constant value per channel, or zeros."""
    rng = np.random.default_rng(seed)
    shape = (h, w) if channels == 1 else (h, w, channels)
    if content == "noise":
        unit = rng.random(shape)
    elif content == "gradient":
        unit = np.broadcast_to(np.linspace(0.0, 1.0, w)[None, :, None] * np.linspace(0.2, 1.0, channels), (h, w,
                                                                                                           channels))
        unit = unit[..., 0] if channels == 1 else unit
    elif content == "constant":
        unit = np.broadcast_to(rng.random(channels), (h, w, channels))
        unit = unit[..., 0] if channels == 1 else unit
    else:
        unit = np.zeros(shape)
    if dtype == "float32":
        return np.ascontiguousarray(unit, np.float32)
    top = np.iinfo(dtype).max
    return np.ascontiguousarray(np.round(unit * top), dtype)


def encode(a: np.ndarray, fmt: str) -> tuple[bytes, np.ndarray | None]:
    """(file bytes, the array the file holds, channels in B G R (A) order; None where the writer converted the
    pixels in a way not spelled out here: lossy JPEG, float32 or uint16 in formats without them)."""
    channels = 1 if a.ndim == 2 else a.shape[2]
    if channels == 2:   # grey + alpha: OpenCV writes none; PIL (8-bit PNG) and tifffile (TIFF) do
        if fmt == "tiff":
            buffer = io.BytesIO()
            tifffile.imwrite(buffer, a, photometric="minisblack", planarconfig="contig", extrasamples=["unassalpha"])
            # 16-bit grey + alpha: OpenCV gives 8 bits of it (test_a_16_bit_grey_alpha_tiff_keeps_its_contrast)
            return buffer.getvalue(), None if a.dtype == np.uint16 else a
        if fmt == "png" and a.dtype == np.uint8:
            buffer = io.BytesIO()
            Image.fromarray(a, "LA").save(buffer, "PNG")
            return buffer.getvalue(), a
        a = np.ascontiguousarray(a[..., 0])   # a format without grey + alpha: the grey channel alone
    ok, buffer = cv2.imencode(FORMATS[fmt], a, [cv2.IMWRITE_JPEG_QUALITY, 95] if fmt == "jpeg" else [])
    assert ok
    exact = fmt == "tiff" or (fmt == "png" and a.dtype != np.float32) or (fmt == "bmp" and a.dtype == np.uint8)
    return buffer.tobytes(), a if exact else None


def upright_bgr(stored: np.ndarray) -> np.ndarray:
    """decode_image's documented result of a stored array: 8-bit BGR, grey repeated in B, G and R, alpha dropped;
    16-bit: "the top 8 of the bits the image uses" (of its grey or colour values)."""
    a = stored[..., None] if stored.ndim == 2 else stored
    a = np.repeat(a[..., :1], 3, axis=2) if a.shape[2] in (1, 2) else a[..., :3]
    if a.dtype == np.uint16:
        a = (a >> (max(8, int(a.max()).bit_length()) - 8)).astype(np.uint8)
    return a


def decoded_or_named_reject(data: bytes, source: str) -> np.ndarray | None:
    """decode_image's image, checked to be 8-bit BGR (H,W,3), or None for a RejectError whose reason starts with the
    file's name; any other exception fails the test."""
    try:
        image = decode_image(data, source)
    except RejectError as err:
        assert err.kind in DECODE_KINDS, err.kind
        assert err.reason.startswith(f"{source}: "), err.reason
        return None
    assert isinstance(image, np.ndarray) and image.dtype == np.uint8, type(image)
    assert image.ndim == 3 and image.shape[2] == 3 and min(image.shape[:2]) >= 1, image.shape
    return image


@st.composite
def arrays(draw, max_side: int = 64):
    h, w = draw(st.integers(1, max_side)), draw(st.integers(1, max_side))
    channels = draw(st.sampled_from([1, 2, 3, 4]))
    dtype = draw(st.sampled_from(["uint8", "uint8", "uint16", "float32"]))
    content = draw(st.sampled_from(["noise", "noise", "gradient", "constant", "zeros"]))
    return make_array(h, w, channels, dtype, content, draw(st.integers(0, 2 ** 32 - 1)))


NAMES = st.sampled_from(["x.png", "left 01.png", "Links Bild.tif", "gauche é.jpg", "左.bmp", "LEFT.PNG",
                         "a b/c d.tiff"])


# --- decode_image ---------------------------------------------------------------------------------------------

@CHEAP
@given(arrays(), st.sampled_from(list(FORMATS)), NAMES)
def test_a_valid_file_decodes_to_the_stored_image(a, fmt, source):
    """A file as PNG / TIFF / BMP / JPEG writers leave it decodes to its stored pixels in 8-bit BGR, grey and alpha
    normalised; float32 (TIFF) may be refused, by a reason that names the file.
    Breaks used: decode_image's 16-bit rule back to the high byte (image >> 8): fails on a 16-bit file that uses
    15 bits; without the GRAY2BGR step: fails on 1-channel files (shape (h, w)). (COLOR_BGRA2RGB for BGRA2BGR
    passes: OpenCV's ANYCOLOR drops alpha itself, that branch is never reached by these files.)"""
    data, stored = encode(a, fmt)
    image = decoded_or_named_reject(data, source)
    if image is None:   # float32, or unassociated alpha (tifffile's grey + alpha), which OpenCV misreads
        assert fmt == "tiff" and (a.dtype == np.float32 or (a.ndim == 3 and a.shape[2] == 2)), (fmt, a.dtype, a.shape)
        return
    assert image.shape == (a.shape[0], a.shape[1], 3), (image.shape, a.shape)
    if stored is not None:
        np.testing.assert_array_equal(image, upright_bgr(stored))


DAMAGE = st.sampled_from(["truncate", "truncate", "flip", "append", "prepend", "garbage", "empty"])


@CHEAP
@given(arrays(), st.sampled_from(list(FORMATS)), DAMAGE, st.data())
def test_damaged_bytes_are_a_named_reject_or_an_image(a, fmt, damage, data):
    """Truncated, flipped, prefixed or suffixed bytes, garbage or nothing: decode_image gives an 8-bit BGR image
    or a RejectError that names the file, nothing else; a file cut short is always a reject (the docstring: "when
    the bytes are not a complete image").
    Breaks used: decode_image without its `image is None` check: fails on garbage (AttributeError on None.dtype);
    its "not a decodable image" reason without the file name: fails. (Without the PNG IEND check it still passes:
    OpenCV's libpng refuses a PNG cut anywhere, IEND included, by itself.)"""
    good, _ = encode(a, fmt)
    if damage == "truncate":
        near_end = data.draw(st.booleans(), label="near the end")   # a lost last chunk / marker (PNG IEND, JPEG EOI)
        raw = good[:data.draw(st.integers(len(good) - min(16, len(good)) if near_end else 0, len(good) - 1),
                              label="cut")]
    elif damage == "flip":
        raw = bytearray(good)
        for i in data.draw(st.lists(st.integers(0, len(good) - 1), min_size=1, max_size=8), label="flips"):
            raw[i] ^= data.draw(st.integers(1, 255), label="xor")
        raw = bytes(raw)
    elif damage == "append":
        raw = good + data.draw(st.binary(min_size=1, max_size=64), label="tail")
    elif damage == "prepend":
        raw = data.draw(st.binary(min_size=1, max_size=16), label="head") + good
    elif damage == "garbage":
        raw = data.draw(st.binary(max_size=512), label="bytes")
    else:
        raw = b""
    image = decoded_or_named_reject(raw, "damaged file.png")
    if damage in ("truncate", "empty"):
        assert image is None, (fmt, len(raw), len(good))


def huge_header(fmt: str, w: int, h: int) -> bytes:
    """A small file whose header declares a w x h image."""
    if fmt == "png":
        chunk = lambda kind, body: (struct.pack(">I", len(body)) + kind + body
                                    + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF))
        return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))
    small = cv2.imencode(FORMATS[fmt], np.full((8, 8, 3), 99, np.uint8))[1].tobytes()
    raw = bytearray(small)
    if fmt == "bmp":
        struct.pack_into("<ii", raw, 18, w, h)
    elif fmt == "jpeg":
        sof = raw.find(b"\xff\xc0")
        struct.pack_into(">HH", raw, sof + 5, h, w)
    else:   # TIFF: ImageWidth (256) and ImageLength (257) of the first IFD, as LONGs
        e = "<" if raw[:2] == b"II" else ">"
        ifd = struct.unpack_from(e + "I", raw, 4)[0]
        for i in range(struct.unpack_from(e + "H", raw, ifd)[0]):
            at = ifd + 2 + 12 * i
            tag = struct.unpack_from(e + "H", raw, at)[0]
            if tag in (256, 257):
                struct.pack_into(e + "HHII", raw, at, tag, 4, 1, w if tag == 256 else h)
    return bytes(raw)


@st.composite
def huge_sizes(draw):
    """(format, w, h): over OpenCV's CV_IO_MAX_IMAGE_PIXELS (2^30), so nothing that size is ever allocated."""
    fmt = draw(st.sampled_from(list(FORMATS)))
    top = 65500 if fmt == "jpeg" else 2 ** 21
    w = draw(st.integers(32769, top))
    h = draw(st.integers(2 ** 30 // w + 1, top))
    return fmt, w, h


@CHEAP
@given(huge_sizes())
@example(("png", 32769, 32768))   # found by this test on 3e58ce2: cv2.error (CV_IO_MAX_IMAGE_PIXELS) escaped
def test_a_header_declaring_a_huge_size_is_a_named_reject(case):
    """A PNG, BMP, TIFF or JPEG header declaring more than 2^30 pixels (in a file of a few hundred bytes) is a
    reject naming the file, and nothing of that size is allocated.
    Break used: decode_image without its `except cv2.error` (the code before b22aedc): fails at the example."""
    fmt, w, h = case
    assert decoded_or_named_reject(huge_header(fmt, w, h), "huge.png") is None


# --- EXIF orientation -----------------------------------------------------------------------------------------

# The displayed image of a stored one S for each EXIF orientation (TIFF 6.0 / EXIF 2.3 tag 0x0112)
ORIENTATIONS = {1: lambda s: s, 2: lambda s: s[:, ::-1], 3: lambda s: s[::-1, ::-1], 4: lambda s: s[::-1],
                5: lambda s: s.transpose(1, 0, 2), 6: lambda s: np.rot90(s, -1), 7: lambda s: s[::-1, ::-1]
                .transpose(1, 0, 2), 8: lambda s: np.rot90(s, 1)}


def exif_app1(orientation: int, endian: str = "MM", make: bool = False) -> bytes:
    """An APP1 Exif segment whose IFD0 holds the Orientation tag (SHORT), after a Make tag (ASCII) if make."""
    e = "<" if endian == "II" else ">"
    entries = [struct.pack(e + "HHI", 0x010F, 2, 4) + b"cam\0"] if make else []
    entries.append(struct.pack(e + "HHIH2x", 0x0112, 3, 1, orientation))
    ifd = struct.pack(e + "H", len(entries)) + b"".join(entries) + struct.pack(e + "I", 0)
    payload = b"Exif\0\0" + endian.encode() + struct.pack(e + "HI", 42, 8) + ifd
    return b"\xff\xe1" + struct.pack(">H", len(payload) + 2) + payload


def with_orientation(jpeg: bytes, orientation: int, endian: str = "MM", after_jfif: bool = False,
                     make: bool = False) -> bytes:
    """The JPEG with an Exif APP1 right after SOI, or after the JFIF APP0 segment."""
    at = 2 + (2 + struct.unpack(">H", jpeg[4:6])[0] if after_jfif and jpeg[2:4] == b"\xff\xe0" else 0)
    return jpeg[:at] + exif_app1(orientation, endian, make) + jpeg[at:]


@st.composite
def oriented_files(draw):
    """(file bytes, the orientation, the stored image as decode_image gives it untagged): a JPEG with an APP1 built
    here, or a TIFF with the Orientation tag (tifffile); tags 1-8 and values no orientation has."""
    h, w = draw(st.integers(1, 40)), draw(st.integers(1, 40))
    a = make_array(h, w, draw(st.sampled_from([1, 3])), "uint8", "noise", draw(st.integers(0, 2 ** 32 - 1)))
    orientation = draw(st.sampled_from([1, 2, 3, 4, 5, 6, 7, 8] * 3 + [0, 9, 255, 65535]))
    if draw(st.integers(0, 4)) == 0:
        buffer = io.BytesIO()
        rgb = a if a.ndim == 2 else a[..., ::-1]
        tifffile.imwrite(buffer, rgb, photometric="minisblack" if a.ndim == 2 else "rgb",
                         extratags=[(274, "H", 1, orientation, True)])
        return buffer.getvalue(), orientation, upright_bgr(a)
    plain = cv2.imencode(".jpg", a, [cv2.IMWRITE_JPEG_QUALITY, draw(st.sampled_from([50, 95]))])[1].tobytes()
    data = with_orientation(plain, orientation, draw(st.sampled_from(["II", "MM"])), draw(st.booleans()),
                            draw(st.booleans()))
    return data, orientation, decode_image(plain, "plain.jpg")


@CHEAP
@given(oriented_files())
def test_an_orientation_tag_turns_the_image_upright_or_is_refused_by_name(case):
    """A file whose orientation tag says it was taken turned is read as the camera meant it (the stored pixels of
    the same file without the tag, turned as the tag says), or refused with a reason naming the file and the tag;
    a value no orientation has is read as stored or refused.
    Breaks used: decode_image with cv2.IMREAD_UNCHANGED (which ignores the tag), or with IMREAD_IGNORE_ORIENTATION
    added: fails; decode_image turning every portrait result 180 degrees more (tag 6 read as 8): fails."""
    data, orientation, stored = case
    try:
        image = decode_image(data, "turned photo.jpg")
    except RejectError as err:   # refused: by a reason naming the file and the tag (none is refused today)
        assert err.reason.startswith("turned photo.jpg: ") and "orientation" in err.reason.lower(), err.reason
        return
    np.testing.assert_array_equal(image, ORIENTATIONS.get(orientation, ORIENTATIONS[1])(stored))


@pytest.mark.parametrize("orientation", [6, 8])
def test_orientations_6_and_8_are_the_quarter_turns(orientation):
    """Tag 6 (the camera turned 90 degrees clockwise to show it: the top row becomes the right column) and tag 8 (the
    other way), spelled out pixel by pixel on a lossless TIFF and a JPEG's decoded pixels.
    Breaks used: decode_image with IMREAD_IGNORE_ORIENTATION: fails; decode_image turning every portrait result
    180 degrees more (6 read as 8, 8 as 6): fails."""
    rng = np.random.default_rng(orientation)
    h, w = 5, 8
    stored = rng.integers(0, 255, (h, w, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, stored[..., ::-1], photometric="rgb", extratags=[(274, "H", 1, orientation, True)])
    plain = cv2.imencode(".jpg", stored, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    for data, pixels in ((buffer.getvalue(), stored), (with_orientation(plain, orientation), decode_image(plain, "p"))):
        image = decode_image(data, "turned.jpg")
        expected = np.empty((w, h, 3), np.uint8)
        for i in range(w):
            for j in range(h):   # 6: shown[i, j] = stored[h-1-j, i]; 8: shown[i, j] = stored[j, w-1-i]
                expected[i, j] = pixels[h - 1 - j, i] if orientation == 6 else pixels[j, w - 1 - i]
        np.testing.assert_array_equal(image, expected)


# --- read_image and check_pair: what calibrate_pair does with a pair before matching --------------------------

SIDE_KINDS = ["texture", "texture", "texture", "blank", "low_contrast", "corrupt", "truncated", "empty", "missing",
              "folder", "float_tiff"]
RIGHT_ONLY = ["same_as_left", "other_size"]


def grey(h: int, w: int, value: int, spread: int, seed: int) -> np.ndarray:
    """A 1-channel image around value, +-spread (0: constant)."""
    rng = np.random.default_rng(seed)
    return np.clip(value + rng.integers(-spread, spread + 1, (h, w)), 0, 255).astype(np.uint8)


def write_side(path: Path, kind: str, h: int, w: int, fmt: str, seed: int, like: bytes | None = None):
    """Write one side's file of a kind; returns what decode_image must give for it (an array; "same": the left
    side's), None where it must refuse it."""
    if kind == "missing":
        return None
    if kind == "folder":
        path.mkdir()
        return None
    if kind == "same_as_left":
        path.write_bytes(like)
        return "same"
    if kind in ("corrupt", "empty"):
        path.write_bytes(np.random.default_rng(seed).bytes(64) if kind == "corrupt" else b"")
        return None
    if kind == "float_tiff":
        path.write_bytes(encode(make_array(h, w, 3, "float32", "noise", seed), "tiff")[0])
        return None
    if kind == "texture":   # strong texture (grey-level std about 70), grey: its grey-level std is its B, G, R std
        a, fmt_used = make_array(h, w, 1, "uint8", "noise", seed), fmt
    else:   # blank: one grey level; low_contrast: +-1 grey level (std <= 1, under min_contrast 2)
        a, fmt_used = grey(h, w, seed % 256, 0 if kind == "blank" else 1, seed), fmt if fmt != "jpeg" else "png"
    data, stored = encode(a, fmt_used)
    if kind == "truncated":
        path.write_bytes(data[:len(data) // 2])
        return None
    path.write_bytes(data)
    return upright_bgr(stored) if stored is not None else decode_image(data, "same bytes")


@st.composite
def pair_specs(draw):
    h, w = draw(st.integers(1, 48)), draw(st.integers(1, 48))
    left = draw(st.sampled_from(SIDE_KINDS))
    right = draw(st.sampled_from(SIDE_KINDS + RIGHT_ONLY * 2))
    return dict(h=h, w=w, left=left, right=right, fmt_left=draw(st.sampled_from(list(FORMATS))),
                fmt_right=draw(st.sampled_from(list(FORMATS))), seed=draw(st.integers(0, 2 ** 31)),
                names=draw(st.sampled_from([("left.png", "right.png"), ("Links é.tif", "Rechts é.tif"),
                                            ("a b left.bmp", "a b right.bmp"), ("左.jpg", "右.jpg")])))


def check_as_calibrate_does(left_path: Path, right_path: Path) -> RejectError | None:
    """read_image of both sides and check_pair, as calibrate_pair does before matching; the RejectError or None."""
    pair = calibrate.Pair("pair", left_path, right_path)
    try:
        left, right = calibrate.read_image(left_path), calibrate.read_image(right_path)
        calibrate.check_pair(left, right, pair, CONFIG)
    except RejectError as err:
        return err
    return None


@CHEAP
@given(pair_specs())
def test_read_and_check_pair_reject_what_cannot_be_calibrated_by_name(scratch, spec):
    """A pair with a missing, unreadable, undecodable, blank (one grey level, or +-1) side, of two sizes, or the
    same image twice is a reject of that kind whose reason names the file (the first bad one: left, then right);
    any other pair passes. Nothing but RejectError escapes.
    Breaks used: check_pair without its np.array_equal check: fails on same_as_left; its blank test against 0.5
    instead of min_contrast: fails on low_contrast; without its size check: fails on other_size; read_image
    catching no OSError: fails on a missing file (FileNotFoundError escapes)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        lp, rp = Path(tmp) / spec["names"][0], Path(tmp) / spec["names"][1]
        h, w = spec["h"], spec["w"]
        expected_left = write_side(lp, spec["left"], h, w, spec["fmt_left"], spec["seed"])
        rh, rw = (h + 1, w) if spec["right"] == "other_size" else (h, w)
        right_kind = "texture" if spec["right"] == "other_size" else spec["right"]
        if right_kind == "same_as_left" and not lp.is_file():
            right_kind = "texture"
        expected_right = write_side(rp, right_kind, rh, rw, spec["fmt_right"], spec["seed"] + 1,
                                    lp.read_bytes() if right_kind == "same_as_left" else None)
        if isinstance(expected_right, str):
            expected_right = expected_left
        err = check_as_calibrate_does(lp, rp)
        for path, expected in ((lp, expected_left), (rp, expected_right)):
            if expected is None:   # this side cannot be read or decoded
                assert err is not None and err.kind in DECODE_KINDS | {"unreadable_image"}, (path, err)
                assert str(path) in err.reason, err.reason
                return
        if expected_left.shape != expected_right.shape:
            assert err is not None and err.kind == "size_mismatch", err
            assert str(lp) in err.reason and str(rp) in err.reason, err.reason
            return
        for path, expected in ((lp, expected_left), (rp, expected_right)):
            if expected.std() < CONFIG["min_contrast"]:   # these blanks are grey: grey-level std = the BGR std
                assert err is not None and err.kind == "blank_image", err
                assert str(path) in err.reason, err.reason
                return
        if np.array_equal(expected_left, expected_right):
            assert err is not None and err.kind == "identical_images", err
            assert str(lp) in err.reason and str(rp) in err.reason, err.reason
            return
        assert err is None, err


@FINDING
@given(st.integers(1, 64), st.integers(1, 64), st.tuples(*[st.integers(0, 255)] * 3), st.booleans(),
       st.sampled_from(LOSSLESS))
@example(1, 2, (0, 0, 5), False, "png")
def test_a_constant_colour_image_is_a_blank_image(scratch, h, w, colour, on_the_left, fmt):
    """An image of one colour has no texture to match: a blank_image reject naming it, whatever the colour, beside
    a checkerboard of the same size (grey-level std 127).
    Break used: none needed (it fails as the code is); check_pair on the grey-level std
    (cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).std()) makes it pass (checked); the grey case passes in the test
    above."""
    assume(h * w >= 2)   # a 1x1 checkerboard is blank too
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        blank, other = Path(tmp) / "blank.png", Path(tmp) / "texture.png"
        blank.write_bytes(encode(np.full((h, w, 3), colour, np.uint8), fmt)[0])
        board = (np.indices((h, w)).sum(0) % 2 * 255).astype(np.uint8)
        other.write_bytes(encode(board, fmt)[0])
        err = check_as_calibrate_does(*((blank, other) if on_the_left else (other, blank)))
        assert err is not None and err.kind == "blank_image" and str(blank) in err.reason, err


@FINDING
@given(st.integers(1, 32), st.integers(1, 32), st.integers(0, 2 ** 32 - 1), st.sampled_from(["uint8", "uint16"]))
@example(1, 1, 0, "uint8")
def test_an_rgba_tiff_keeps_its_colours_or_is_refused_naming_its_alpha(h, w, seed, dtype):
    """An RGBA TIFF with unassociated alpha (as PIL and tifffile write RGBA): OpenCV's reader multiplies its
    colours by alpha (found here: [[0,1,3]] for [[10,69,162]]), so decode_image refuses it naming the tag.
    Break used: the ExtraSamples check removed (the colours come back multiplied)."""
    rgba = make_array(h, w, 4, dtype, "noise", seed)
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, rgba, photometric="rgb", planarconfig="contig", extrasamples=["unassalpha"])
    try:
        image = decode_image(buffer.getvalue(), "rgba.tif")
    except RejectError as err:
        assert err.kind == "unsupported_image" and err.reason.startswith("rgba.tif: ") and "ExtraSamples" in err.reason
        return
    np.testing.assert_array_equal(image, upright_bgr(rgba[..., [2, 1, 0, 3]]))


@FINDING
@given(st.integers(1, 32), st.integers(1, 32), st.integers(0, 2 ** 32 - 1), st.integers(9, 15))
@example(1, 1, 0, 9)
def test_a_16_bit_grey_alpha_tiff_keeps_its_contrast_or_is_refused(h, w, seed, bits):
    """OpenCV narrows a 16-bit grey + alpha TIFF to 8 bits itself (found here: 1 for 163), before decode_image's
    "bits the image uses" can apply: refused naming the tag. Break used: the ExtraSamples check removed."""
    grey16 = (make_array(h, w, 1, "uint16", "noise", seed) >> (16 - bits)) | np.uint16(1 << (bits - 1))
    stored = np.stack([grey16, np.full_like(grey16, 65535)], axis=2)
    buffer = io.BytesIO()
    tifffile.imwrite(buffer, stored, photometric="minisblack", planarconfig="contig", extrasamples=["unassalpha"])
    try:
        image = decode_image(buffer.getvalue(), "grey alpha.tif")
    except RejectError as err:
        assert err.kind == "unsupported_image" and err.reason.startswith("grey alpha.tif: ") and "alpha" in err.reason
        return
    np.testing.assert_array_equal(image, upright_bgr(stored))


# --- find_pairs on generated folder trees ---------------------------------------------------------------------

CHARS = list("aAbxXz09 _-.éÉüßΩ日")   # no letter of left, right, im0 or im1: a stem never makes a pair by itself
STEM = st.text(alphabet=st.sampled_from(CHARS), min_size=1, max_size=6)
FOLDER = st.one_of(st.just(""), STEM.filter(lambda s: s.strip(".") != "" and s not in (".", "..")))
SIDES = [("left", "right"), ("Left", "Right"), ("LEFT", "RIGHT")]
SUFFIXES = [".png", ".PNG", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".ppm", ".pgm"]


def documented_name(text: str) -> str:
    """calibrate's pair name of a left image's path (no suffix), as its Pair comment documents it: [A-Za-z0-9_.-],
    runs of anything else one "_", none at either end ("pair" if nothing is left)."""
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "pair"


def pair_paths(layout: str, folder: str, stem: str, side: tuple, suffix: str, post: str) -> tuple[str, str]:
    """(left, right) relative paths of one pair in a documented layout."""
    up = f"{folder}/" if folder else ""
    if layout == "folders":   # LEFT/RIGHT subfolders with the same file names
        return f"{up}{side[0]}/{stem}{suffix}", f"{up}{side[1]}/{stem}{suffix}"
    if layout == "names":     # names that differ only in left <-> right (LeftRGB_0001, x_leftImg8bit)
        return f"{up}{stem}{side[0]}{post}{suffix}", f"{up}{stem}{side[1]}{post}{suffix}"
    stem = stem.rstrip("0123456789") or "a"   # Middlebury im0 / im1: no digit just before or after
    post = post.lstrip("0123456789")
    return f"{up}{stem}im0{post}{suffix}", f"{up}{stem}im1{post}{suffix}"


MUTATIONS = {   # how a twin's folder and stem differ from its pair's: by case, or not at all after the sanitising
    "case": str.swapcase,
    "space": lambda s: s.replace("_", " ") if "_" in s else s.replace(" ", "_") if " " in s else s + " ",
    "unicode": lambda s: re.sub(r"[^A-Za-z0-9_.-]", "ü" if "é" in s else "é", s) if re.search(r"[^A-Za-z0-9_.-]", s)
    else s + "é",
    "edge": lambda s: "_" + s,
}


@st.composite
def folder_trees(draw, max_pairs: int = 4, twins: bool = True):
    """A list of (left, right) relative paths: pairs in the documented layouts, names with spaces, unicode and case,
    and (twins) pairs whose names collide after the sanitising (a b / a_b, é / ü, _a / a, x.png / x.bmp) or differ
    only by case."""
    pairs, files = [], set()
    for _ in range(draw(st.integers(1, max_pairs))):
        layout, folder, stem = draw(st.sampled_from(["folders", "names", "names", "im0"])), draw(FOLDER), draw(STEM)
        side, suffix = draw(st.sampled_from(SIDES)), draw(st.sampled_from(SUFFIXES))
        post = draw(st.sampled_from(["", "RGB_0001", "Img8bit", "_x"]))
        candidates = [pair_paths(layout, folder, stem, side, suffix, post)]
        if twins and draw(st.integers(0, 2)) == 0:
            how = draw(st.sampled_from([*MUTATIONS, "suffix"]))
            if how == "suffix":
                candidates.append(pair_paths(layout, folder, stem, side, ".bmp" if suffix != ".bmp" else ".png", post))
            else:
                change = MUTATIONS[how]
                twin_folder = change(folder) if folder and draw(st.booleans()) else folder
                candidates.append(pair_paths(layout, twin_folder, change(stem) if twin_folder == folder else stem,
                                             side, suffix, post))
        for rel in candidates:
            if any(part in (".", "..") for p in rel for part in p.split("/")):
                continue
            new = files | set(rel)
            dirs = {"/".join(p.split("/")[:k]) for p in new for k in range(1, p.count("/") + 1)}
            if any(p in files for p in rel) or new & dirs:
                continue
            pairs.append(rel)
            files = new
    return pairs


def build_tree(root: Path, pairs: list, drop: frozenset = frozenset()) -> None:
    """Empty files at the pairs' paths (find_pairs reads no image), but those in drop."""
    for rel in (p for pair in pairs for p in pair if p not in drop):
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(b"")


def found_pairs(root: Path) -> list:
    """The pairs found whose right image is there (the others are rejects: no_right_image)."""
    return [pair for pair in calibrate.find_pairs([str(root)]) if pair.right.exists()]


@CHEAP
@given(folder_trees())
def test_find_pairs_finds_every_pair_of_a_folder(scratch, pairs):
    """Every pair written in a documented layout (left/ and right/ folders in any case, left <-> right in a name,
    Middlebury im0 / im1) is found, with its own right image, and no other; each pair has a name of its own, in
    [A-Za-z0-9_.-]: the sanitised path, and where several pairs meet in one, a short hash of its own path (the
    same on every run).
    Breaks used: _to_right always "right": fails on Left/ beside left/ (both paired with right/); find_pairs with
    p.suffix in IMAGE_SUFFIXES (not .lower()): fails on .PNG; rig.unique_names returning the names as they are (the
    code before c449c45): fails on left/0.png beside left/0 .png; its hash over the name instead of the path:
    fails (two alike)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        root = Path(tmp) / "in ü"
        build_tree(root, pairs)
        found = found_pairs(root)
        got = {(str(p.left.relative_to(root)), str(p.right.relative_to(root))) for p in found}
        assert got == {(str(Path(a)), str(Path(b))) for a, b in pairs}
        names = [p.name for p in found]
        assert len(set(names)) == len(names), names
        bases = [documented_name(str(p.left.relative_to(root).with_suffix(""))) for p in found]
        for name, base in zip(names, bases):
            assert re.fullmatch(r"[A-Za-z0-9_.-]+", name) and name not in (".", ".."), name
            alike = [b.casefold() for b in bases].count(base.casefold())   # case-blind file systems: one folder
            assert name == base if alike == 1 else re.fullmatch(re.escape(base) + r"-[0-9a-f]{8}", name), (name, base)
        assert [p.name for p in found_pairs(root)] == names   # the same on every run


@FINDING
@given(folder_trees(), st.data())
@example([("left/A.png", "right/A.png"), ("left/a.png", "right/a.png")], ["right/A.png"])
def test_an_image_is_in_one_pair_at_most(scratch, pairs, drop):
    """With some right images missing, no right image is the partner of two left images, and no image is both a
    left and a right.
    Break used: none needed (it fails as the code is); on the code before c449c45 (exact partners only) it
    passes."""
    if not isinstance(drop, list):   # generated: some of the right images left out
        files = [pair[1] for pair in pairs]
        drop = drop.draw(st.lists(st.sampled_from(files), unique=True, max_size=len(files) - 1), label="drop")
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        root = Path(tmp) / "in"
        build_tree(root, pairs, frozenset(drop))
        found = found_pairs(root)
        rights = [p.right for p in found]
        assert len(set(rights)) == len(rights), [(str(p.left), str(p.right)) for p in found]
        assert not {p.left for p in found} & set(rights)


@FINDING
@given(folder_trees())
@example([("left/A.png", "right/A.png"), ("left/a.png", "right/a.png")])
def test_pair_names_differ_in_more_than_case(scratch, pairs):
    """Break used: none needed (it fails as the code is); rig.unique_names counting names casefolded makes it
    pass (checked)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        build_tree(Path(tmp), pairs)
        names = [p.name for p in found_pairs(Path(tmp))]
        assume(len(set(names)) == len(names))   # names alike: the test above
        names = [n.casefold() for n in names]
        assert len(set(names)) == len(names), names


# --- calibrate.main -------------------------------------------------------------------------------------------

_GOOD: dict = {}


def good_pair(seed: int, fmt: str) -> tuple[bytes, bytes]:
    """A 64x48 textured pair (the right view 3 px over) that calibrates, as file bytes (cached)."""
    if (seed, fmt) not in _GOOD:
        rng = np.random.default_rng(seed)
        base = cv2.GaussianBlur(rng.integers(0, 255, (56, 72, 3), dtype=np.uint8), (3, 3), 0)
        _GOOD[seed, fmt] = tuple(encode(np.ascontiguousarray(view), fmt)[0]
                                 for view in (base[4:52, 4:68], base[4:52, 1:65]))
    return _GOOD[seed, fmt]


# kind -> the side whose file is bad (named in the reason), "both" (either may be named), or the verdict
MAIN_KINDS = {"good": "calibrated", "corrupt": "one", "empty": "one", "truncated": "one", "blank": "one",
              "float_tiff": "one", "other_size": "both", "identical": "both", "turned_right": "right",
              "tiny": "either"}


def pair_files(kind: str, side: str, seed: int, fmt: str) -> tuple[bytes, bytes]:
    left, right = good_pair(seed % 3, fmt)
    bad = {"corrupt": np.random.default_rng(seed).bytes(100), "empty": b"", "truncated": None,
           "blank": encode(np.full((48, 64), seed % 256, np.uint8), "png")[0],
           "float_tiff": encode(make_array(48, 64, 3, "float32", "noise", seed), "tiff")[0]}
    if kind in bad:
        data = bad[kind] if kind != "truncated" else (left if side == "left" else right)[:200]
        return (data, right) if side == "left" else (left, data)
    if kind == "other_size":
        return left, encode(make_array(40, 64, 3, "uint8", "noise", seed), "png")[0]
    if kind == "identical":
        return left, left
    jl, jr = good_pair(seed % 3, "jpeg")
    if kind == "turned_right":   # the right camera's file says "turned 90 degrees": read turned, 48x64
        return jl, with_orientation(jr, 6)
    if kind == "tiny":
        h, w = 1 + seed % 8, 1 + (seed // 8) % 8
        return tuple(encode(make_array(h, w, 3, "uint8", "noise", seed + k), "png")[0] for k in (0, 1))
    return left, right


COSTLY = {"good"}


@st.composite
def calibrate_cases(draw, kinds=tuple(MAIN_KINDS), twins=True):
    """A case for calibrate.main: "pair" (LEFT RIGHT) or "folder" mode, the pairs (relative paths, kind, bad side,
    format, seed), --allow-prior-only, and where --out is (beside the inputs, or inside the input folder)."""
    mode = draw(st.sampled_from(["pair", "folder", "folder"]))
    if mode == "pair":
        names = draw(st.sampled_from([("left.png", "right.png"), ("a b é.png", "a b ü.png"), ("L.tif", "R.tif"),
                                      ("left_rect.png", "right_rect.png")]))
        rels = [names]
    else:
        rels = draw(folder_trees(max_pairs=2, twins=twins))
    pairs, costly = [], False
    for rel in rels:   # one pair a case at most that gets to the solver's fit (0.5-1 s each)
        kind = draw(st.sampled_from([k for k in kinds if not (costly and k in COSTLY)] or kinds))
        costly |= kind in COSTLY
        pairs.append(dict(rel=rel, kind=kind, side=draw(st.sampled_from(["left", "right"])),
                          fmt=draw(st.sampled_from(list(FORMATS))), seed=draw(st.integers(0, 255))))
    return dict(mode=mode, pairs=pairs, allow_prior_only=draw(st.integers(0, 3)) == 0,
                out=draw(st.sampled_from(["beside", "beside", "inside", "input"])))


def hashes(root: Path) -> dict:
    return {str(p): hashlib.sha256(p.read_bytes()).hexdigest() for p in root.rglob("*") if p.is_file()}


def run_main(argv: list[str]) -> tuple[int, str]:
    """calibrate.main's exit status (argparse's SystemExit: its code) and what it wrote to stderr."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            status = calibrate.main(argv)
        except SystemExit as exit_:   # argparse: a clean exit
            status = exit_.code
    return status, err.getvalue()


def run_case(tmp: Path, case: dict) -> dict:
    """Write the case's files, run calibrate.main on them, check what holds for every case; returns what the
    case-specific checks need."""
    root = tmp / "in é x"
    for pair in case["pairs"]:
        left, right = pair_files(pair["kind"], pair["side"], pair["seed"], pair["fmt"])
        for rel, data in zip(pair["rel"], (left, right)):
            (root / rel).parent.mkdir(parents=True, exist_ok=True)
            (root / rel).write_bytes(data)
    out = {"beside": tmp / "out", "inside": root / "out", "input": root}[case["out"]]
    before = hashes(root)
    paths = [[root / rel for rel in pair["rel"]] for pair in case["pairs"]]
    inputs = [str(p) for p in paths[0]] if case["mode"] == "pair" else [str(root)]
    argv = inputs + ["--out", str(out), "--quiet"] + (["--allow-prior-only"] if case["allow_prior_only"] else [])
    status, stderr = run_main(argv)
    assert type(status) is int and status in EXIT_STATUSES, (status, stderr)
    assert "Traceback" not in stderr, stderr
    after = hashes(root)
    assert {p: h for p, h in after.items() if p in before} == before, "an input file was changed or deleted"
    rejects = json.loads((out / "rejects.json").read_text()) if (out / "rejects.json").is_file() else None
    return dict(root=root, out=out, status=status, stderr=stderr, rejects=rejects, paths=paths)


def check_outcome(case: dict, result: dict) -> None:
    """Every pair calibrated or rejected (none dropped), each in a folder of its own; no calibration.json beside
    a reject of its pair; the exit status says which; a bad image's reject names its file. Nothing here assumes
    how calibrate names a pair's folder: the calibrated are the calibration.json files under OUT."""
    out, status, rejects, paths = result["out"], result["status"], result["rejects"], result["paths"]
    if rejects is None:   # an error before any pair: exit 2, its message names the input or the output folder
        named = [result["root"], out, *(p for pair in paths for p in pair)]
        assert status == 2 and any(f"error: {p}" in result["stderr"] for p in named), result["stderr"]
        return
    single = len(paths) == 1   # one pair: its files in OUT itself; more: OUT/<pair>/
    names = [r["pair"] for r in rejects]
    assert len(set(names)) == len(names), f"two rejects under one name: {names}"
    for name in names:
        folder = out if single else out / name
        assert not (folder / "calibration.json").exists(), f"{name}: rejected, and its calibration.json is there"
    written = sorted(p.parent for p in out.rglob("calibration.json"))
    assert len(written) + len(rejects) == len(paths), (f"{len(paths)} pairs: {len(written)} calibrated, "
                                                        f"{len(rejects)} rejected", names, written)
    if written:
        keys = pd.read_parquet(out / "calibrations.parquet")["key"]
        assert keys.nunique() == len(written), (sorted(set(keys)), written)
        assert single or set(keys) == {w.name for w in written}, (sorted(set(keys)), written)
    by_left = {r["left"]: r for r in rejects}
    for pair, (lp, rp) in zip(case["pairs"], paths):
        reject, verdict = by_left.get(str(lp)), MAIN_KINDS[pair["kind"]]
        if reject is None:
            assert verdict in ("calibrated", "either"), (pair, "calibrated")
            continue
        assert reject["right"] == str(rp), reject
        assert reject["kind"] in PAIR_KINDS | {"no_geometric_fit", "output_is_input"}, reject
        assert str(lp) in reject["reason"] or str(rp) in reject["reason"], reject
        if reject["kind"] == "output_is_input":   # left_rect.png / right_rect.png with --out their folder
            continue
        assert verdict != "calibrated", (pair, reject)
        bad = {"one": [lp if pair["side"] == "left" else rp], "right": [rp], "both": [lp, rp]}.get(verdict, [])
        assert not bad or any(str(p) in reject["reason"] for p in bad), (pair, reject)
    assert status == (0 if not rejects else 1 if written else 2), (status, len(rejects), written)


@FULL
@given(calibrate_cases())
def test_calibrate_main_on_good_and_bad_pairs(scratch, case):
    """calibrate.main on one pair or a folder of pairs, good and bad (corrupt, empty, truncated, blank, float32,
    sizes differ, identical, one side turned by its EXIF tag, tiny), with and without --allow-prior-only, --out
    beside the inputs or inside their folder: it returns 0, 1 or 2 and never raises; no input changes; every pair
    is calibrated or listed in rejects.json, never both, and a bad image's reject names it.
    Breaks used: calibrate() leaving a blank_image reject out of rejects.json: fails (a pair neither calibrated nor
    rejected); main returning 1 when every pair was rejected: fails; calibrate_pair appending a byte to pair.right
    after write_all: fails (an input changed); calibrate_pair raising a reject after write_all: fails; without
    check_pair: fails (an identical pair calibrated)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        result = run_case(Path(tmp), case)
        check_outcome(case, result)
    event(f"exit {result['status']}")   # --hypothesis-show-statistics: what the cases reached
    event(f"{case['mode']} mode, --out {case['out']}" + (", --allow-prior-only" if case["allow_prior_only"] else ""))
    for pair in case["pairs"]:
        event(f"pair kind {pair['kind']}")


@settings(max_examples=20, **SETTINGS)
@given(huge_sizes(), st.booleans())
@example(("png", 32769, 32768), False)   # found by this test on 3e58ce2: a cv2.error traceback out of main
def test_calibrate_main_rejects_a_file_declaring_a_huge_size(scratch, size, folder):
    """One pair or a folder whose left image's header declares a huge size: exit 2, the file named on stderr.
    Break used: decode_image without its `except cv2.error`: fails at the example (cv2.error out of main)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        fmt, w, h = size
        root = Path(tmp) / "in"
        root.mkdir()
        (root / f"left{FORMATS[fmt]}").write_bytes(huge_header(fmt, w, h))
        (root / f"right{FORMATS[fmt]}").write_bytes(good_pair(0, fmt)[1])
        inputs = [str(root)] if folder else [str(root / f"left{FORMATS[fmt]}"), str(root / f"right{FORMATS[fmt]}")]
        status, stderr = run_main(inputs + ["--out", str(Path(tmp) / "out"), "--quiet"])
        assert status == 2 and str(root / f"left{FORMATS[fmt]}") in stderr, (status, stderr)


@settings(max_examples=2, **SETTINGS)
@given(calibrate_cases(kinds=("good", "corrupt"), twins=True))
@example({"mode": "folder", "pairs": [{"rel": ("a b/left.png", "a b/right.png"), "kind": "good", "side": "left",
                                       "fmt": "png", "seed": 0},
                                      {"rel": ("a_b/left.png", "a_b/right.png"), "kind": "corrupt", "side": "left",
                                       "fmt": "png", "seed": 0}], "allow_prior_only": False, "out": "beside"})
def test_calibrate_main_with_names_that_collide(scratch, case):
    """Pairs whose names meet after the sanitising (a b / a_b, é / ü, x.png / x.bmp), good and bad: each is
    calibrated into a folder of its own or rejected, never both. Found by this test on 3e58ce2 (the example: the
    good pair's calibration.json beside a rejects.json listing a_b_left; two good twins: one silently replaced
    the other, exit 0, "1 of 2 pairs calibrated"), fixed in c449c45.
    Break used: rig.unique_names returning names as they are: fails at the example."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        check_outcome(case, run_case(Path(tmp), case))


@settings(max_examples=1, **SETTINGS)
@given(st.sampled_from(["corrupt", "blank", "identical"]), st.booleans(), st.sampled_from(list(FORMATS)))
@example("corrupt", False, "png")
def test_a_pair_rejected_on_a_second_run_leaves_no_calibration(scratch, bad, single, fmt):
    """Calibrate a folder, make one pair bad, calibrate it again into the same --out: the rejected pair's
    calibration.json (and the rest of its files) is gone. Found by this test on 3e58ce2 (out/a_left/
    calibration.json beside a rejects.json listing a_left), fixed in c449c45.
    Break used: calibrate() without its _drop_stale call: fails at the example."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        root, out = Path(tmp) / "in", Path(tmp) / "out"
        rels = [("a/left.png", "a/right.png")] + ([] if single else [("b/left.png", "b/right.png")])
        for kind, rel in zip(("good", "corrupt"), rels):   # b: rejected on both runs (one calibration a run)
            for path, data in zip(rel, pair_files(kind, "left", 0, fmt)):
                (root / path).parent.mkdir(parents=True, exist_ok=True)
                (root / path).write_bytes(data)
        argv = [str(root), "--out", str(out), "--quiet"]
        assert run_main(argv)[0] == (0 if single else 1)
        left, right = pair_files(bad, "left", 1, fmt)
        (root / rels[0][0]).write_bytes(left)
        (root / rels[0][1]).write_bytes(right)
        status, stderr = run_main(argv)
        rejects = json.loads((out / "rejects.json").read_text())
        assert status == 2 and len(rejects) == len(rels), (status, rejects)
        folder = out if single else out / next(r["pair"] for r in rejects if r["left"] == str(root / rels[0][0]))
        assert not (folder / "calibration.json").exists(), "a calibration.json beside the reject of its pair"


@FINDING
@given(st.sampled_from(["a/im0.png", "a/left.png", "aleft.png", "x/LeftRGB_01.png"]), st.integers(0, 2))
@example("a/im0.png", 0)
def test_outputs_into_the_input_folder_never_overwrite_another_pair(scratch, first, seed):
    """Break used: none needed (it fails as the code is)."""
    with tempfile.TemporaryDirectory(dir=scratch) as tmp:
        root = Path(tmp) / "in"
        first_right = str(calibrate.partner(Path(first)))
        name = documented_name(str(Path(first).with_suffix("")))
        second = f"{name}/left_rect.png"
        second_right = str(calibrate.partner(Path(second)))
        for (lp, rp), s in (((first, first_right), seed), ((second, second_right), seed + 1)):
            for rel, data in zip((lp, rp), good_pair(s, "png")):
                (root / rel).parent.mkdir(parents=True, exist_ok=True)
                (root / rel).write_bytes(data)
        before = hashes(root)
        status, stderr = run_main([str(root), "--out", str(root), "--quiet"])
        after = hashes(root)
        assert status in EXIT_STATUSES
        assert {p: h for p, h in after.items() if p in before} == before, "an input file was overwritten"
