"""One on-disk format for everything the project learns: a versioned ``.npz`` of named arrays + a JSON header.

Why one module: the recogniser's model and the learning's state file must both
be files a user can hand around without risk, so each is a plain zip of
``.npy`` arrays read with ``allow_pickle=False`` (a file can never run code),
a JSON header carrying a format name and a version (a reader refuses what it
does not know instead of misreading it), and a SHA-256 per array (a flipped
byte is named, not silently used). Writes go to ``<name>.tmp`` and are renamed
over the target, so a reader never sees half a file.

    save(path, "protege-recognizer", 1, {"params": {...}}, {"weights": w})
    header, arrays = load(path, "protege-recognizer", 1, required=("weights",))
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

#: Reserved header keys (written and checked by this module, not by the caller).
RESERVED = ("format", "version", "sha256")


class ModelFileError(Exception):
    """A model or state file that is missing, corrupt, of another format or of an unknown version.

    ``path`` names the file (None when the problem is not about one file); ``reason`` says what is wrong.
    """

    def __init__(self, path: str | os.PathLike | None, reason: str) -> None:
        self.path = None if path is None else Path(path)
        self.reason = reason
        super().__init__(f"{self.path}: {reason}" if self.path is not None else reason)


def digest(array: np.ndarray) -> str:
    """SHA-256 of an array's dtype, shape and bytes (what the header stores per array)."""
    a = np.ascontiguousarray(array)
    h = hashlib.sha256()
    h.update(str(a.dtype).encode())
    h.update(str(a.shape).encode())
    h.update(a.tobytes())
    return h.hexdigest()


def save(path: str | os.PathLike, fmt: str, version: int, header: Mapping[str, Any],
         arrays: Mapping[str, np.ndarray]) -> None:
    """Write `header` (JSON-able) and `arrays` to `path` atomically (write ``<name>.tmp``, then rename)."""
    clash = sorted(set(header) & set(RESERVED))
    if clash:
        raise ValueError(f"header keys {clash} are reserved by the model-file format")
    if "header" in arrays:
        raise ValueError("no array may be called 'header'")
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    for k, a in arrays.items():
        if a.dtype.kind == "O":
            raise ValueError(f"array {k!r} holds Python objects: a model file stores plain numbers only")
    full = {**header, "format": fmt, "version": int(version), "sha256": {k: digest(v) for k, v in arrays.items()}}
    blob = np.frombuffer(json.dumps(full, sort_keys=True).encode("utf-8"), dtype=np.uint8)
    buf = io.BytesIO()
    np.savez_compressed(buf, header=blob, **arrays)
    write_atomically(path, buf.getvalue())


def write_atomically(path: str | os.PathLike, data: bytes | str) -> Path:
    """Write `data` to `path` through ``<name>.tmp`` renamed over it: a reader, or a run stopped in the middle,
    never sees half a file (every file the project keeps: model files, run summaries, experiment checkpoints)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode("utf-8") if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def load(path: str | os.PathLike, fmt: str, version: int,
         required: Sequence[str] = ()) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a file written by :func:`save`: (header without the reserved keys, arrays).

    Raises :class:`ModelFileError` naming `path` for a missing, unreadable, foreign (other `fmt`), other-version,
    incomplete (an array of `required` absent) or tampered (checksum mismatch) file.
    """
    path = Path(path)
    try:
        z = np.load(path, allow_pickle=False)
        if not isinstance(z, np.lib.npyio.NpzFile):
            raise ModelFileError(path, f"not a {fmt} file (a bare array, not an archive)")
        with z:
            missing = sorted({"header", *required} - set(z.files))
            if missing:
                raise ModelFileError(path, f"not a {fmt} file (missing {missing})")
            raw = {k: z[k] for k in z.files}
    except ModelFileError:
        raise
    except FileNotFoundError:
        raise ModelFileError(path, "no such file") from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        raise ModelFileError(path, f"unreadable or corrupt file ({type(exc).__name__}: {exc})") from None
    try:
        header = json.loads(raw.pop("header").tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(path, f"corrupt header ({exc})") from None
    if not isinstance(header, dict) or header.get("format") != fmt:
        raise ModelFileError(path, f"not a {fmt} file")
    if header.get("version") != version:
        raise ModelFileError(path, f"file version {header.get('version')!r}; this reader knows version {version}")
    sums = header.pop("sha256", None)
    if not isinstance(sums, dict):
        raise ModelFileError(path, "corrupt header (no checksums)")
    for k, a in raw.items():
        if sums.get(k) != digest(a):
            raise ModelFileError(path, f"array {k!r} does not match its checksum")
    header.pop("format")
    header.pop("version")
    return header, raw
