"""Traffic tools: spy (print decoded samples), hz (rates), nodes (who is alive).

Each is a pure ``main(settings, ...)`` function taking zenoh settings, so tests
and other programs can call them; the CLI only parses arguments.
"""

from __future__ import annotations

import collections
import inspect
import json
import sys
import threading
import time
from dataclasses import dataclass
from typing import IO, Any

import msgpack
import zenoh

from .keys import Keys
from .messages import Clock, DecodeError, Message, NodeStatus, decode_any
from .zconfig import ZenohSettings, open_session

_BULKY = 48  # bytes fields longer than this are shown by length


@dataclass(frozen=True)
class ToolParams:
    """Defaults of the traffic tools."""

    window: float = 1.0  # s between hz reports (wall time; the rates are in sim time under a sim clock)
    bulky: int = _BULKY  # bytes fields longer than this are shown by length
    digits: int = 4  # floats are rounded to this many decimals for display


def register_kinds() -> None:
    """Import the modules that register message kinds outside runtime/ (CAN frames, IR packets, robot status),
    so every kind on the wire decodes; lazily, because runtime/ never imports them at import time."""
    import importlib

    for module in ("protege.hardware.backends.zenoh_can", "protege.hardware.backends.sim_ir",
                   "protege.agents.robot_node"):
        try:
            importlib.import_module(module)
        except ImportError:  # a partial install: those kinds then show as ?kind
            pass


def _short(value: Any, params: ToolParams = ToolParams()) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return f"<{len(value)} bytes>" if len(value) > params.bulky else value.hex()
    if isinstance(value, float):
        return round(value, params.digits)
    if isinstance(value, list):
        return [_short(v, params) for v in value]
    if isinstance(value, dict):
        return {k: _short(v, params) for k, v in value.items()}
    return value


def _can_fields(fields: dict[str, Any]) -> dict[str, Any]:
    """A CAN frame by its command name and values (the ODrive-like protocol of hardware/can_protocol.py)."""
    import can

    from protege.hardware import can_protocol

    msg = can.Message(arbitration_id=fields.get("arbitration_id", 0), is_extended_id=fields.get("is_extended_id", False),
                      is_remote_frame=fields.get("is_remote_frame", False),
                      is_error_frame=fields.get("is_error_frame", False), dlc=fields.get("dlc", 0),
                      data=fields.get("data", b""))
    try:
        frame = can_protocol.decode(msg)
    except can_protocol.CanDecodeError as exc:
        return {**fields, "undecoded": str(exc)}
    out: dict[str, Any] = {"node": frame.node_id, "cmd": frame.name}
    if frame.remote:
        out["remote"] = True
    out.update(frame.values)
    out["timestamp"] = fields.get("timestamp")
    return out


def _ir_fields(fields: dict[str, Any]) -> dict[str, Any]:
    """An IR packet by its fields (hardware/ir_protocol.py): channel, mode, motor steps or action code."""
    from protege.hardware import ir_protocol

    try:
        frame = ir_protocol.decode(fields.get("data", b""))
    except ir_protocol.IRDecodeError as exc:
        return {**fields, "undecoded": str(exc)}
    packet = {"channel": frame.channel, "toggle": frame.toggle, "mode": frame.mode}
    if frame.mode == "pwm":
        packet.update(left=frame.left, right=frame.right)
    else:
        packet["action"] = hex(frame.action)
    rest = {k: v for k, v in fields.items() if k != "data"}
    return {**rest, **packet}


_DECODERS = {"can_frame": _can_fields, "ir_packet": _ir_fields}


def describe(payload: bytes) -> tuple[str, dict[str, Any]]:
    """(kind, fields) of a payload, for display; undecodable payloads are described, not raised.

    CAN frames show their command and values, IR packets their fields (the raw bytes are in ``protege record``)."""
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
    decoder = _DECODERS.get(kind)
    return kind, (decoder(fields) if decoder else fields)


def _jsonable(value: Any) -> Any:
    if isinstance(value, (bytes, bytearray)):
        return value.hex() if len(value) <= _BULKY else f"<{len(value)} bytes>"
    if isinstance(value, float):
        return round(value, 6)
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    return value


def team_keyexprs(prefix: str, *, camera: bool = False) -> list[str]:
    """Key expressions covering a team's keys; without `camera`, everything but the camera frames
    (each 2.7 MB at 30 Hz), by subscribing to each top-level chunk of :class:`Keys` apart."""
    if camera:
        return [f"{prefix}/**"]
    chunks: set[str] = set()
    probe = Keys("t")
    for name in dir(Keys):
        fn = getattr(probe, name)
        if name.startswith("_") or not callable(fn) or name == "node_of":
            continue
        try:
            key = fn("x") if inspect.signature(fn).parameters else fn()
        except (TypeError, ValueError):
            continue
        if isinstance(key, str) and key.startswith(probe.prefix + "/"):
            chunks.add(key[len(probe.prefix) + 1:].split("/")[0])
    chunks.discard("**")
    chunks.discard("camera")
    return [f"{prefix}/{c}/**" for c in sorted(chunks)] + [f"{prefix}/camera/*/calibration"]  # c/** matches c too


def spy(settings: ZenohSettings, keyexpr: str | list[str], *, count: int | None = None,
        duration: float | None = None, out: IO[str] = sys.stdout, stop: threading.Event | None = None,
        fields: list[str] | None = None, as_json: bool = False, params: ToolParams = ToolParams()) -> int:
    """Print every sample on `keyexpr` (one or several) as ``time key kind {fields}``, or one JSON object a
    line with `as_json`; `fields` keeps only those fields. Returns how many were printed."""
    register_kinds()
    stop = stop or threading.Event()
    lock = threading.Lock()
    printed = [0]

    def on_sample(sample: zenoh.Sample) -> None:
        if stop.is_set():
            return
        payload = sample.payload.to_bytes()
        key = str(sample.key_expr)
        kind, shown = describe(payload)
        if fields:
            shown = {f: shown[f] for f in fields if f in shown}
        now = time.time()
        if as_json:
            line = json.dumps({"t": round(now, 6), "key": key, "kind": kind, "fields": _jsonable(shown)})
        else:
            line = f"{now:.3f} {key} {kind} {_short(shown, params)}"
        with lock:
            if count is not None and printed[0] >= count:
                stop.set()
                return
            out.write(line + "\n")
            out.flush()
            printed[0] += 1
            if count is not None and printed[0] >= count:
                stop.set()

    keyexprs = [keyexpr] if isinstance(keyexpr, str) else list(keyexpr)
    with open_session(settings) as session:
        subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]
        stop.wait(duration)
        stop.set()
        for sub in subs:
            sub.undeclare()
    return printed[0]


@dataclass
class KeyRate:
    """One key's figures over one hz window."""

    count: int
    rate: float  # Hz, in the window's time base
    min: float  # s between samples (0 with fewer than two)
    max: float
    std: float
    size: float  # mean bytes per sample


def _rates(stamps: dict[str, list[float]], sizes: dict[str, int], span: float) -> dict[str, KeyRate]:
    table = {}
    for key, ts in stamps.items():
        gaps = [b - a for a, b in zip(ts, ts[1:])]
        mean = sum(gaps) / len(gaps) if gaps else 0.0
        std = (sum((g - mean) ** 2 for g in gaps) / len(gaps)) ** 0.5 if gaps else 0.0
        table[key] = KeyRate(len(ts), len(ts) / span if span > 0 else 0.0, min(gaps, default=0.0),
                             max(gaps, default=0.0), std, sizes[key] / len(ts))
    return table


def hz(settings: ZenohSettings, keyexpr: str, *, window: float | None = None, duration: float | None = None,
       out: IO[str] = sys.stdout, stop: threading.Event | None = None, clock_key: str | None = None,
       wall: bool = False, params: ToolParams = ToolParams()) -> dict[str, float]:
    """Print each key's rate, gaps (min/max/std) and mean size every `window` seconds.

    Under a sim clock (samples on `clock_key`, by default the team's ``clock`` key) the figures are in sim
    time: under lockstep the sim runs slower than the wall clock and a wall-clock rate would mislead.
    `wall` forces wall time. Returns the last rate of each key."""
    window = params.window if window is None else window
    stop = stop or threading.Event()
    lock = threading.Lock()
    stamps: dict[str, list[float]] = collections.defaultdict(list)
    sizes: collections.Counter[str] = collections.Counter()
    sim_t: list[float | None] = [None]
    rates: dict[str, float] = {}
    if clock_key is None:
        parts = keyexpr.split("/")
        clock_key = f"{parts[0]}/{parts[1]}/clock" if len(parts) > 2 and "*" not in parts[1] else None

    def now() -> float:
        return time.monotonic() if wall or sim_t[0] is None else sim_t[0]

    def on_clock(sample: zenoh.Sample) -> None:
        try:
            tick = Clock.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        with lock:
            sim_t[0] = tick.t

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        with lock:
            stamps[key].append(now())
            sizes[key] += len(sample.payload)

    t_end = None if duration is None else time.monotonic() + duration
    with open_session(settings) as session:
        clock_sub = session.declare_subscriber(clock_key, on_clock) if clock_key and not wall else None
        sub = session.declare_subscriber(keyexpr, on_sample)
        with lock:
            last, last_base = now(), "wall" if wall or sim_t[0] is None else "sim"
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(window)
            with lock:
                t = now()
                base = "wall" if wall or sim_t[0] is None else "sim"
                snapshot, sz = dict(stamps), dict(sizes)
                stamps.clear()
                sizes.clear()
            span, last = t - last, t
            changed, last_base = base != last_base, base
            if changed or span < 0:  # the first sim tick came in this window, or a new sim run restarted time
                continue
            table = _rates(snapshot, sz, span)
            out.write(f"--- {span:.2f} s of {base} time"
                      + (f" (clock {clock_key})" if base == "sim" else "") + f", {len(table)} keys\n")
            if table:
                width = max(len(k) for k in table)
                out.write(f"{'key':{width}s} {'Hz':>8s} {'min s':>8s} {'max s':>8s} {'std s':>8s} {'B/msg':>10s}\n")
            for key in sorted(table):
                r = table[key]
                rates[key] = r.rate
                out.write(f"{key:{width}s} {r.rate:8.1f} {r.min:8.3f} {r.max:8.3f} {r.std:8.3f} {r.size:10.0f}\n")
            if not table:
                out.write(f"(no samples on {keyexpr})\n")
            out.flush()
        sub.undeclare()
        if clock_sub is not None:
            clock_sub.undeclare()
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
