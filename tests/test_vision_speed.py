"""Issue #20, vision latency: the faster paths give exactly what the ones they replace gave.

* the frame-noise estimate reads the median off a histogram instead of sorting: the same float as np.median;
* a camera frame's pixels stay a view into the zenoh payload: the same message (or the same DecodeError) as
  CameraFrame.decode, for good frames and every kind of bad one;
* a raw frame is encoded from a view of the image: the same bytes as from a copy.
"""

from __future__ import annotations

import math
import random

import cv2
import msgpack
import numpy as np
import pytest

from protege.runtime.messages import CameraFrame, DecodeError
from protege.vision_server.markers import estimate_noise, to_gray
from protege.vision_server.sources import camera_frame_view, decode_camera_frame, encode_camera_frame


def _noise_by_sorting(image: np.ndarray, row_step: int = 4) -> float:
    """The estimate as it was: np.median of the |differences| of neighbouring pixels."""
    rows = image[::row_step]
    gray = to_gray(rows) if rows.ndim == 3 else rows
    d = np.abs(np.diff(gray.astype(np.int16), axis=1))
    with np.errstate(all="ignore"):
        return float(np.median(d)) / (0.6745 * math.sqrt(2.0)) if d.size else float("nan")


def test_the_noise_estimate_is_the_median_it_replaces():
    rng = np.random.default_rng(3)
    images = [rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8), np.zeros((48, 64, 3), np.uint8),
              np.full((9, 2), 200, np.uint8), rng.integers(0, 256, (3, 1, 3), dtype=np.uint8)]
    for _ in range(60):
        h, w = (int(v) for v in rng.integers(1, 50, 2))
        base = rng.integers(0, 256)
        images.append((base + rng.normal(0, rng.uniform(0, 20), (h, w, 3))).clip(0, 255).astype(np.uint8))
        images.append(rng.integers(0, 256, (h, w), dtype=np.uint8))
    for image in images:
        for step in (1, 4):
            want, got = _noise_by_sorting(image, step), estimate_noise(image, step)
            assert got == want or (math.isnan(got) and math.isnan(want)), (image.shape, step, got, want)


def _frames() -> list[CameraFrame]:
    rng = np.random.default_rng(5)
    img = rng.integers(0, 256, (48, 64, 3), dtype=np.uint8)
    out = [encode_camera_frame(img, 7, 0.25, "main", fmt) for fmt in ("bgr8", "gray8", "jpeg", "png")]
    out.append(CameraFrame(2 ** 40, -1.5, "c" * 40, 64, 48, "bgr8", bytes(64 * 48 * 3)))  # uint64, str8, bin32
    out.append(CameraFrame(-3, 1, "", 1, 1, "gray8", b"\x01"))  # negative fixint, an int where a float goes
    return out


def _mutations(fields: dict, rng: random.Random):
    odd = [None, True, -1, 2 ** 33, 0.5, float("nan"), "x", b"\x00", [1], {"a": 1}, msgpack.ExtType(1, b"z")]
    for key in fields:
        yield {k: v for k, v in fields.items() if k != key}
        for value in rng.sample(odd, 5):
            yield {**fields, key: value}
    yield {**fields, "extra": [1, 2]}  # an unknown field of a type this reader does not parse itself
    yield {**fields, "extra": 1.5, **{f"k{i}": i for i in range(20)}}  # a map of more than 15 entries
    yield {**fields, "data": "text, not bin"}


def _outcome(decode, payload: bytes):
    try:
        m = decode(payload)
    except DecodeError as exc:
        return "refused", str(exc)
    return "ok", repr((m.seq, m.t_capture, type(m.t_capture), m.camera, m.width, m.height, m.format,
                       bytes(m.data)))  # repr: a NaN equals a NaN


def test_a_camera_frame_read_without_copying_is_the_frame_decode_reads():
    rng = random.Random(2)
    for frame in _frames():
        payload = frame.encode()
        assert _outcome(camera_frame_view, payload) == _outcome(CameraFrame.decode, payload)
        view = camera_frame_view(payload)
        assert isinstance(view.data, memoryview) and view.data.obj is payload  # no copy of the pixels
        if frame.format in ("bgr8", "gray8"):
            assert np.array_equal(decode_camera_frame(view).image, decode_camera_frame(CameraFrame.decode(payload)).image)
        fields = msgpack.unpackb(payload, raw=False)
        bad = [payload[:-1], payload + b"\x00", payload[:5], b"", b"\xc1", b"\x93\x01\x02\x03"]
        bad += [msgpack.packb(m, use_bin_type=True) for m in _mutations(fields, rng)]
        bad += [bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40))) for _ in range(30)]
        for p in bad:
            assert _outcome(camera_frame_view, p) == _outcome(CameraFrame.decode, p), p[:60]


@pytest.mark.parametrize("fmt", ["bgr8", "gray8"])
def test_a_raw_frame_encoded_from_a_view_is_the_bytes_a_copy_gave(fmt):
    img = np.random.default_rng(1).integers(0, 256, (48, 64, 3), dtype=np.uint8)
    pixels = img if fmt == "bgr8" else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    copied = CameraFrame(4, 0.5, "main", 64, 48, fmt, pixels.tobytes())
    assert encode_camera_frame(img, 4, 0.5, "main", fmt).encode() == copied.encode()
    strided = np.ascontiguousarray(img[:, ::-1])[:, ::-1]  # not C-contiguous: copied once, still the same bytes
    assert encode_camera_frame(strided, 4, 0.5, "main").encode() == CameraFrame(
        4, 0.5, "main", 64, 48, "bgr8", np.ascontiguousarray(strided).tobytes()).encode()
