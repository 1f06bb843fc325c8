"""Camera sources behind one small interface: zenoh camera frames, cv2.VideoCapture, in-memory arrays.

The vision server reads a simulated camera and a real one the same way. A
source hands out :class:`Frame` objects (newest first for live sources; a
frame that was overwritten before it was read is counted as skipped) and never
raises on a bad frame: a frame of the wrong size or with a corrupt payload is
dropped and counted, and the next one is read.
"""

from __future__ import annotations

import struct
import threading
import time
from dataclasses import dataclass
from typing import Any, Iterable, Sequence

import cv2
import numpy as np

from ..runtime.messages import CameraFrame, DecodeError

FORMATS = ("gray8", "bgr8", "jpeg", "png")


class FrameFormatError(ValueError):
    """A camera frame whose payload does not match its header (or cannot be decoded)."""


@dataclass(frozen=True)
class Frame:
    seq: int
    t_capture: float  # s; sim time for the sim camera, wall time for a real one
    image: np.ndarray  # (H, W, 3) BGR uint8, or (H, W) gray uint8
    camera: str = ""


def decode_camera_frame(msg: CameraFrame, expected_size: tuple[int, int] | None = None) -> Frame:
    """The image inside a CameraFrame; raises FrameFormatError when header and payload disagree."""
    w, h = msg.width, msg.height
    if w <= 0 or h <= 0:
        raise FrameFormatError(f"frame {msg.seq}: size {w}x{h} is not positive")
    if expected_size is not None and (w, h) != tuple(expected_size):
        raise FrameFormatError(f"frame {msg.seq}: size {w}x{h}, expected {expected_size[0]}x{expected_size[1]}")
    fmt = msg.format
    if fmt == "bgr8" or fmt == "gray8":
        channels = 3 if fmt == "bgr8" else 1
        if len(msg.data) != w * h * channels:
            raise FrameFormatError(f"frame {msg.seq}: {fmt} {w}x{h} needs {w * h * channels} bytes, "
                                   f"got {len(msg.data)}")
        arr = np.frombuffer(msg.data, dtype=np.uint8)
        image = arr.reshape(h, w, 3) if channels == 3 else arr.reshape(h, w)
    elif fmt in ("jpeg", "png"):
        image = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise FrameFormatError(f"frame {msg.seq}: {fmt} payload does not decode")
        if image.shape[1] != w or image.shape[0] != h:
            raise FrameFormatError(f"frame {msg.seq}: header says {w}x{h}, {fmt} image is "
                                   f"{image.shape[1]}x{image.shape[0]}")
    else:
        raise FrameFormatError(f"frame {msg.seq}: unknown format {fmt!r} (use one of {', '.join(FORMATS)})")
    return Frame(msg.seq, msg.t_capture, image, msg.camera)


# ------------------------------------------------------------------ a camera frame without copying its pixels
# Why: msgpack copies a frame's 2.7 MB of pixels into a new bytes object, a third of a millisecond (more when
# memory is busy) on the path from the camera to every robot's decision. A frame is a flat map of scalars and one
# bin; reading that map here lets `data` stay a view into the payload. Anything else the map holds (an array, a
# nested map, an extension) and the checked decoder decides, so what is accepted and refused does not change.

_FIXED = {0xc0: None, 0xc2: False, 0xc3: True}
_SIZED = {0xcc: ">B", 0xcd: ">H", 0xce: ">I", 0xcf: ">Q", 0xd0: ">b", 0xd1: ">h", 0xd2: ">i", 0xd3: ">q",
          0xca: ">f", 0xcb: ">d"}
_LENGTH = {0xd9: ">B", 0xda: ">H", 0xdb: ">I", 0xc4: ">B", 0xc5: ">H", 0xc6: ">I"}  # str8/16/32, bin8/16/32


class _NotFlat(Exception):
    pass


def _value(buf: memoryview, i: int) -> tuple[Any, int]:
    """The msgpack scalar, str or bin (a view) at `i`, and where the next one starts."""
    tag = buf[i]
    if tag <= 0x7f:
        return tag, i + 1
    if tag >= 0xe0:
        return tag - 0x100, i + 1
    if 0xa0 <= tag <= 0xbf:
        n, i = tag - 0xa0, i + 1
        return str(buf[i:i + n], "utf-8"), i + n
    if tag in _FIXED:
        return _FIXED[tag], i + 1
    fmt = _SIZED.get(tag)
    if fmt is not None:
        return struct.unpack_from(fmt, buf, i + 1)[0], i + 1 + struct.calcsize(fmt)
    fmt = _LENGTH.get(tag)
    if fmt is None:
        raise _NotFlat
    n = struct.unpack_from(fmt, buf, i + 1)[0]
    i += 1 + struct.calcsize(fmt)
    if i + n > len(buf):
        raise _NotFlat
    return (str(buf[i:i + n], "utf-8") if tag >= 0xd9 else buf[i:i + n]), i + n


def camera_frame_view(payload: bytes) -> CameraFrame:
    """The CameraFrame in `payload`, its ``data`` a read-only view into `payload` (no copy of the pixels).

    Accepts and refuses what ``CameraFrame.decode`` does (DecodeError), with the same message."""
    buf = memoryview(payload)
    try:
        tag = buf[0]
        if 0x80 <= tag <= 0x8f:
            count, i = tag - 0x80, 1
        elif tag == 0xde:
            count, i = struct.unpack_from(">H", buf, 1)[0], 3
        else:
            raise _NotFlat
        fields: dict[str, Any] = {}
        for _ in range(count):
            key, i = _value(buf, i)
            if type(key) is not str:
                raise _NotFlat
            value, i = _value(buf, i)
            fields[key] = bytes(value) if type(value) is memoryview and key != "data" else value
        if i != len(buf) or type(fields.get("data")) is not memoryview:
            raise _NotFlat
    except (_NotFlat, IndexError, struct.error, UnicodeDecodeError):
        return CameraFrame.decode(payload)
    data = fields["data"]
    fields["data"] = b""  # checked as the rest of the map is, then the view goes in its place
    message = CameraFrame.from_dict(fields)
    message.data = data  # type: ignore[assignment]  # a bytes-like view: np.frombuffer and len() take it
    return message


def encode_camera_frame(image: np.ndarray, seq: int, t_capture: float, camera: str, fmt: str = "bgr8",
                        jpeg_quality: int = 95) -> CameraFrame:
    """A CameraFrame carrying `image` (for a camera bridge, benches and tests). For bgr8 and gray8, ``data`` is a
    view of the image's pixels, not a copy (msgpack packs a view as it packs bytes): encode or publish the frame
    before changing `image`."""
    data: bytes | memoryview
    if fmt == "bgr8":
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError("bgr8 needs an (H, W, 3) image")
        data = memoryview(np.ascontiguousarray(image, dtype=np.uint8)).cast("B")
    elif fmt == "gray8":
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        data = memoryview(np.ascontiguousarray(g, dtype=np.uint8)).cast("B")
    elif fmt in ("jpeg", "png"):
        params = [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality] if fmt == "jpeg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
        ok, buf = cv2.imencode(".jpg" if fmt == "jpeg" else ".png", image, params)
        if not ok:
            raise ValueError(f"could not encode the image as {fmt}")
        data = buf.tobytes()
    else:
        raise ValueError(f"unknown format {fmt!r} (use one of {', '.join(FORMATS)})")
    return CameraFrame(seq=seq, t_capture=t_capture, camera=camera, width=int(image.shape[1]),
                       height=int(image.shape[0]), format=fmt, data=data)  # type: ignore[arg-type]  # bytes-like


class FrameSource:
    """A camera: `read()` the next frame (None when none is ready), `close()` when done."""

    def __init__(self) -> None:
        self.frames_read = 0
        self.dropped = 0  # malformed frames thrown away
        self.skipped = 0  # good frames overwritten by a newer one before they were read
        self.exhausted = False  # a finite source (a file, an array) has no more frames

    def read(self, timeout: float | None = None) -> Frame | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def counters(self) -> dict[str, int]:
        return {"frames": self.frames_read, "dropped": self.dropped, "skipped": self.skipped}

    def __enter__(self) -> "FrameSource":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __iter__(self):
        while not self.exhausted:
            frame = self.read(timeout=1.0)
            if frame is not None:
                yield frame


class ArraySource(FrameSource):
    """Frames from memory (tests, replays); a bad entry is dropped and counted like a bad camera frame."""

    def __init__(self, images: Iterable[np.ndarray], t0: float = 0.0, dt: float = 1.0 / 30.0, camera: str = "main",
                 expected_size: tuple[int, int] | None = None) -> None:
        super().__init__()
        self._images = iter(images)
        self._seq = 0
        self._t0, self._dt = t0, dt
        self.camera = camera
        self.expected_size = expected_size

    def read(self, timeout: float | None = None) -> Frame | None:
        while True:
            try:
                image = next(self._images)
            except StopIteration:
                self.exhausted = True
                return None
            seq = self._seq
            self._seq += 1
            if not _plausible(image, self.expected_size):
                self.dropped += 1
                continue
            self.frames_read += 1
            return Frame(seq, self._t0 + seq * self._dt, image, self.camera)


def _plausible(image: Any, expected_size: tuple[int, int] | None) -> bool:
    if not isinstance(image, np.ndarray) or image.dtype != np.uint8 or image.ndim not in (2, 3) or image.size == 0:
        return False
    if image.ndim == 3 and image.shape[2] not in (1, 3):
        return False
    return expected_size is None or (image.shape[1], image.shape[0]) == tuple(expected_size)


class VideoCaptureSource(FrameSource):
    """cv2.VideoCapture: a device index, a URL (rtsp://, http://) or a video file.

    A file is read frame by frame (none skipped). Its frames' `t_capture` is
    the file's own timestamp (the container's presentation time, s from the
    start of the file; the frame rate's multiples when the container has
    none). With `realtime` a file is paced at that time: frame k is handed
    out no earlier than its timestamp after the first read, and its
    `t_capture` is then the wall time it was due (so it lines up with a live
    team's clock). A live device or stream is read on a background thread
    that keeps only the newest frame, so a slow detector never falls behind
    the camera; its `t_capture` is the wall time of the grab.
    """

    def __init__(self, target: int | str, camera: str = "main", expected_size: tuple[int, int] | None = None,
                 live: bool | None = None, realtime: bool = False) -> None:
        super().__init__()
        self.camera = camera
        self.expected_size = expected_size
        self._cap = cv2.VideoCapture(target)
        if not self._cap.isOpened():
            raise OSError(f"cv2.VideoCapture could not open {target!r}")
        is_file = isinstance(target, str) and "://" not in target
        self.live = (not is_file) if live is None else live
        self.realtime = realtime and not self.live
        self._wall0: float | None = None  # wall time at which the file's t = 0 is due (realtime)
        fps = self._cap.get(cv2.CAP_PROP_FPS)
        self._dt = 1.0 / fps if fps and fps > 0 else 1.0 / 30.0
        self._last_t = float("-inf")
        self._seq = 0
        self._latest: Frame | None = None
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        if self.live:
            self._thread = threading.Thread(target=self._run, name="videocapture", daemon=True)
            self._thread.start()

    def _grab(self) -> Frame | None | bool:
        ok, image = self._cap.read()
        if not ok:
            return False
        seq = self._seq
        self._seq += 1
        if not _plausible(image, self.expected_size):
            self.dropped += 1
            return None
        if self.live:
            return Frame(seq, time.time(), image, self.camera)
        t = self._file_time(seq)
        if self.realtime:
            now = time.time()
            if self._wall0 is None:
                self._wall0 = now - t
            due = self._wall0 + t
            if due > now:
                time.sleep(due - now)
            t = due
        return Frame(seq, t, image, self.camera)

    def _file_time(self, seq: int) -> float:
        """The frame's timestamp in the file (s); the frame rate's multiple when the container gives none."""
        msec = self._cap.get(cv2.CAP_PROP_POS_MSEC)
        t = msec / 1000.0 if msec and msec > 0 else seq * self._dt
        if seq > 0 and t <= self._last_t:  # a container without timestamps reports 0 (or repeats)
            t = seq * self._dt if seq * self._dt > self._last_t else self._last_t + self._dt
        self._last_t = t
        return t

    def _run(self) -> None:
        failures = 0
        while not self._stop.is_set():
            got = self._grab()
            if got is False:
                failures += 1
                if failures > 50:
                    with self._cond:
                        self.exhausted = True
                        self._cond.notify_all()
                    return
                time.sleep(0.01)
                continue
            failures = 0
            if got is None:
                continue
            with self._cond:
                if self._latest is not None:
                    self.skipped += 1
                self._latest = got
                self._cond.notify_all()

    def read(self, timeout: float | None = None) -> Frame | None:
        if not self.live:
            while True:
                got = self._grab()
                if got is False:
                    self.exhausted = True
                    return None
                if got is not None:
                    self.frames_read += 1
                    return got
        with self._cond:
            if self._latest is None and not self.exhausted:
                self._cond.wait(timeout)
            frame, self._latest = self._latest, None
        if frame is not None:
            self.frames_read += 1
        return frame

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        self._cap.release()


class ZenohFrameSource(FrameSource):
    """CameraFrame messages from camera/<cam>/frame; keeps the newest, counts skipped and malformed ones.

    The zenoh callback only stores the payload bytes (no decoding, no
    locking beyond a swap), so it never holds up zenoh's threads; decoding
    happens in `read()` on the caller's thread.
    """

    def __init__(self, session: Any, key: str, camera: str = "main",
                 expected_size: tuple[int, int] | None = None) -> None:
        super().__init__()
        self.camera = camera
        self.key = key
        self.expected_size = expected_size
        self.last_error = ""
        self._cond = threading.Condition()
        self._pending: bytes | None = None
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        payload = sample.payload.to_bytes()
        with self._cond:
            if self._pending is not None:
                self.skipped += 1
            self._pending = payload
            self._cond.notify()

    def read(self, timeout: float | None = None) -> Frame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            with self._cond:
                while self._pending is None:
                    remaining = None if deadline is None else deadline - time.monotonic()
                    if remaining is not None and remaining <= 0:
                        return None
                    self._cond.wait(remaining)
                payload, self._pending = self._pending, None
            frame = self.decode(payload)
            if frame is not None:
                return frame

    def decode(self, payload: bytes) -> Frame | None:
        """One payload to a Frame, or None (dropped and counted) when it is malformed."""
        try:
            frame = decode_camera_frame(camera_frame_view(payload), self.expected_size)
        except (DecodeError, FrameFormatError) as exc:
            self.dropped += 1
            self.last_error = str(exc)
            return None
        self.frames_read += 1
        return frame

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except Exception:
            pass


class ImageFolderSource(FrameSource):
    """Still images of a folder (sorted by name) as frames `dt` apart: a recording saved as pictures."""

    SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")

    def __init__(self, folder: str, camera: str = "main", expected_size: tuple[int, int] | None = None,
                 dt: float = 1.0 / 30.0) -> None:
        super().__init__()
        from pathlib import Path

        self.files = sorted(p for p in Path(folder).iterdir() if p.suffix.lower() in self.SUFFIXES)
        if not self.files:
            raise OSError(f"{folder}: no images ({', '.join(self.SUFFIXES)}) in this folder")
        self.camera, self.expected_size, self._dt = camera, expected_size, dt
        self._next = 0

    def read(self, timeout: float | None = None) -> Frame | None:
        while self._next < len(self.files):
            seq = self._next
            self._next += 1
            image = cv2.imread(str(self.files[seq]), cv2.IMREAD_COLOR)
            if image is None or not _plausible(image, self.expected_size):
                self.dropped += 1
                continue
            self.frames_read += 1
            return Frame(seq, seq * self._dt, image, self.camera)
        self.exhausted = True
        return None


def open_source(spec: str, *, team: str = "default", camera: str = "main", session: Any = None,
                expected_size: tuple[int, int] | None = None, realtime: bool = False) -> FrameSource:
    """A source from its command-line spelling: "zenoh", a device index ("0"), a URL, a video file or a
    folder of images. `realtime` paces a file at its own timestamps (see VideoCaptureSource).

    For "zenoh" without a session, one is opened from the environment
    (PROTEGE_ROUTER / ZENOH_CONFIG) and closed with the source.
    """
    if spec == "zenoh":
        from ..runtime.keys import Keys
        from ..runtime.zconfig import ZenohSettings, open_session

        own = session is None
        s = open_session(ZenohSettings.from_env()) if own else session
        src = ZenohFrameSource(s, Keys(team).camera_frame(camera), camera, expected_size)
        if own:
            close = src.close

            def close_all() -> None:
                close()
                s.close()

            src.close = close_all  # type: ignore[method-assign]
        return src
    import os

    if os.path.isdir(spec):
        return ImageFolderSource(spec, camera, expected_size)
    target: int | str = int(spec) if spec.isdigit() else spec
    return VideoCaptureSource(target, camera, expected_size, realtime=realtime)


def write_video(path: str, images: Sequence[np.ndarray], fps: float = 30.0, fourcc: str = "FFV1") -> None:
    """Write frames to a video file losslessly (FFV1 by default; used by tests and for recordings)."""
    if not images:
        raise ValueError("no frames to write")
    h, w = images[0].shape[:2]
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    if not writer.isOpened():
        raise OSError(f"cv2.VideoWriter cannot write {fourcc} to {path}")
    try:
        for image in images:
            writer.write(image)
    finally:
        writer.release()
