"""Traffic tools: spy (print decoded samples), hz (rates), nodes (who is alive).

Each is a pure ``main(settings, ...)`` function taking zenoh settings, so tests
and other programs can call them; the CLI only parses arguments.
"""

from __future__ import annotations

import collections
import sys
import threading
import time
from typing import IO, Any

import msgpack
import zenoh

from .messages import DecodeError, Message, NodeStatus, decode_any
from .zconfig import ZenohSettings, open_session

_BULKY = 48  # bytes fields longer than this are shown by length


def _short(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>" if len(value) > _BULKY else value.hex()
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, list):
        return [_short(v) for v in value]
    if isinstance(value, dict):
        return {k: _short(v) for k, v in value.items()}
    return value


def describe(payload: bytes) -> tuple[str, dict[str, Any]]:
    """(kind, fields) of a payload, for display; undecodable payloads are described, not raised."""
    try:
        message: Message = decode_any(payload)
        fields = message.to_dict()
    except DecodeError as exc:
        try:
            obj = msgpack.unpackb(payload, raw=False)
        except Exception:
            return "undecodable", {"bytes": len(payload), "error": str(exc)}
        if isinstance(obj, dict):
            return f"?{obj.get('kind', 'map')}", {k: v for k, v in obj.items() if k not in ("v", "kind")}
        return "?msgpack", {"value": obj}
    fields.pop("v", None)
    kind = fields.pop("kind")
    return kind, fields


def spy(settings: ZenohSettings, keyexpr: str, *, count: int | None = None, duration: float | None = None,
        out: IO[str] = sys.stdout, stop: threading.Event | None = None) -> int:
    """Print every sample on `keyexpr` as ``key kind {fields}``; returns how many were printed."""
    stop = stop or threading.Event()
    lock = threading.Lock()
    printed = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        if stop.is_set():
            return
        payload = sample.payload.to_bytes()
        kind, fields = describe(payload)
        line = f"{time.time():.3f} {sample.key_expr} {kind} {_short(fields)}"
        with lock:
            if count is not None and printed[0] >= count:
                stop.set()
                return
            out.write(line + "\n")
            out.flush()
            printed[0] += 1
            if count is not None and printed[0] >= count:
                stop.set()

    with open_session(settings) as session:
        sub = session.declare_subscriber(keyexpr, on_sample)
        stop.wait(duration)
        stop.set()
        sub.undeclare()
    return printed[0]


def hz(settings: ZenohSettings, keyexpr: str, *, window: float = 1.0, duration: float | None = None,
       out: IO[str] = sys.stdout, stop: threading.Event | None = None) -> dict[str, float]:
    """Print the rate and mean size of each key matching `keyexpr` every `window` seconds."""
    stop = stop or threading.Event()
    lock = threading.Lock()
    counts: collections.Counter[str] = collections.Counter()
    sizes: collections.Counter[str] = collections.Counter()
    rates: dict[str, float] = {}

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with lock:
            counts[key] += 1
            sizes[key] += len(sample.payload)

    t_end = None if duration is None else time.monotonic() + duration
    with open_session(settings) as session:
        sub = session.declare_subscriber(keyexpr, on_sample)
        last = time.monotonic()
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(window)
            now = time.monotonic()
            with lock:
                snapshot, sz = dict(counts), dict(sizes)
                counts.clear()
                sizes.clear()
            span = now - last
            last = now
            for key in sorted(snapshot):
                rates[key] = snapshot[key] / span
                out.write(f"{key}: {rates[key]:8.1f} Hz  {sz[key] / snapshot[key]:9.0f} B/msg\n")
            if not snapshot:
                out.write(f"(no samples on {keyexpr})\n")
            out.flush()
        sub.undeclare()
    return rates


def rejections(counters: dict[str, int]) -> dict[str, int]:
    """``rejected/<key>/<reason>`` counters summed by reason (the last chunk)."""
    out: dict[str, int] = collections.Counter()
    for name, value in counters.items():
        if name.startswith("rejected/"):
            out[name.rsplit("/", 1)[-1]] += value
    return dict(out)


def nodes(settings: ZenohSettings, prefix: str, *, listen: float = 1.5, out: IO[str] = sys.stdout) -> dict[str, dict]:
    """List live nodes (liveliness tokens under ``<prefix>/alive/*``) with their latest heartbeat."""
    status: dict[str, NodeStatus] = {}

    def on_status(sample: zenoh.Sample) -> None:
        try:
            st = NodeStatus.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        status[st.node] = st

    with open_session(settings) as session:
        sub = session.declare_subscriber(f"{prefix}/status/*", on_status)
        alive = sorted(str(r.ok.key_expr).rsplit("/", 1)[-1]
                       for r in session.liveliness().get(f"{prefix}/alive/*", timeout=2.0) if r.ok is not None)
        time.sleep(listen)
        sub.undeclare()
    table = {}
    for name in alive:
        st = status.get(name)
        row = {"alive": True}
        if st is not None:
            dropped = sum(v for k, v in st.counters.items() if k.startswith("dropped/"))
            row.update(role=st.role, state=st.state, pid=st.pid, uptime=round(st.uptime, 1), dropped=dropped)
            if st.detail:
                row["detail"] = repr(st.detail)  # e.g. why a vision server is uncalibrated
            reasons = rejections(st.counters)
            row["rejected"] = sum(reasons.values())
            if reasons:  # by reason, most first: what the node's input bounds refused (runtime/bounds.py)
                row["why"] = ",".join(f"{r}:{n}" for r, n in sorted(reasons.items(), key=lambda kv: -kv[1]))
        table[name] = row
        extra = " ".join(f"{k}={v}" for k, v in row.items() if k != "alive")
        out.write(f"{name:20s} {extra}\n")
    if not alive:
        out.write(f"(no live nodes under {prefix})\n")
    out.flush()
    return table
