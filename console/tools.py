"""Traffic tools: spy (print decoded samples), hz (rates), nodes (who is alive).

Each is a pure ``main(settings, ...)`` function taking zenoh settings, so tests
and other programs can call them; the CLI only parses arguments.
"""

from __future__ import annotations

import collections
import difflib
import inspect
import json
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
import zenoh

from ..runtime.geometry import FieldSpec
from ..runtime.keys import DEFAULT_ROOT, Keys
from ..runtime.messages import Clock, DecodeError, Message, NodeStatus, decode_any
from ..runtime.zconfig import TeamChoice, ZenohSettings, open_session

_BULKY = 48  # bytes fields longer than this are shown by length


@dataclass(frozen=True)
class ToolParams:
    """Defaults of the traffic tools."""

    window: float = 1.0  # s between hz reports (wall time; the rates are in sim time under a sim clock)
    bulky: int = _BULKY  # bytes fields longer than this are shown by length
    digits: int = 4  # floats are rounded to this many decimals for display
    stamp_head: int = 4096  # bytes of a payload read for the sim time it carries (hz's gaps)
    rate_samples: int = 100  # hz: a key's rate and gaps are over at most its last this many samples ...
    rate_horizon: float = 10.0  # ... heard within this many s (of the report's time base) of the report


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


#: The kinds shown (and given a Foxglove `decoded` field) by what their bytes mean: kind -> fields -> decoded fields.
DECODERS = {"can_frame": _can_fields, "ir_packet": _ir_fields}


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
    decoder = DECODERS.get(kind)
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


class KeyExprError(ValueError):
    """A key expression zenoh cannot use (``protege//x``): said as such, not as a team that is not there."""


def check_keyexpr(expr: str) -> str:
    """`expr` if zenoh can subscribe to it; else a KeyExprError naming the rule it breaks."""
    try:
        zenoh.KeyExpr(expr)
    except zenoh.ZError as exc:
        why = str(exc).split(" at /", 1)[0]  # zenoh appends the Rust source path
        raise KeyExprError(f"invalid key expression {expr!r}: {why.split(': ', 1)[-1]}") from None
    return expr


def resolve_keyexpr(expr: str, team: TeamChoice) -> str:
    """A key expression as given on the command line: one starting with the protege root (``protege/...``) or
    zenoh's admin space (``@/...``) as it is; ``/x/y`` is ``x/y`` (a key outside protege); anything else is under
    the team (``robot/*/pose`` -> ``protege/<team>/robot/*/pose``), as ROS resolves a relative topic in its
    namespace, so one command works on every team. KeyExprError for one zenoh refuses."""
    if expr.startswith((DEFAULT_ROOT + "/", "@")) or expr == DEFAULT_ROOT:
        return check_keyexpr(expr)
    if expr.startswith("/"):
        return check_keyexpr(expr[1:])
    return check_keyexpr(f"{team.prefix}/{expr}")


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
    load_decoders()  # here, not in a callback that may still run while Ctrl-C ends the interpreter
    with open_session(settings) as session:
        subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]
        try:
            stop.wait(duration)
        finally:  # Ctrl-C too: no sample is handled once the tool is ending
            stop.set()
            for sub in subs:
                sub.undeclare()
    return printed[0]


def load_decoders() -> None:
    """Import what DECODERS use (python-can, the wire protocols) before samples arrive."""
    import can  # noqa: F401

    from protege.hardware import can_protocol, ir_protocol  # noqa: F401


@dataclass
class KeyRate:
    """One key's figures over one hz window."""

    count: int
    rate: float  # Hz, in the window's time base
    min: float  # s between samples (0 with fewer than two)
    max: float
    std: float
    size: float  # mean bytes per sample
    stamped: bool = False  # the gaps are between the sim times the samples carry, not the times they were heard


#: The field holding the sim time (under a sim clock) a sample of each kind is about: the gaps hz shows are
#: between these where a sample has one. Reception can only be stamped with the last clock tick heard, and a
#: sample published just before or just after its tick's clock (the sim puts frames and truth first, a vision
#: server's detections come later) lands on one tick or the next: 30 Hz keys then show gaps of 0 and 2 ticks.
#: (node_status's t_wall and can_frame's timestamp are wall time; camera_calibration's t is a translation.)
SIM_STAMP = {"clock": "t", "camera_frame": "t_capture", "detection_frame": "t_capture", "robot_pose": "t_capture",
             "truth": "t", "episode_event": "t", "recognized": "t", "prediction": "t", "learning_preference": "t",
             "imitator_model": "t", "robot_status": "t", "ir_packet": "t_sent", "command_record": "t_start"}


def sample_stamp(payload: bytes, params: ToolParams = ToolParams()) -> float | None:
    """The sim time a protege payload carries (its kind's SIM_STAMP field), reading the msgpack map only up to
    that field, in its first ``params.stamp_head`` bytes (every kind puts it before any bulk: a camera frame's pixels are not
    decoded); None without one."""
    unpacker = msgpack.Unpacker(raw=False)
    unpacker.feed(memoryview(payload)[:params.stamp_head])
    try:
        n = unpacker.read_map_header()
        kind, stamp_field = None, None
        for _ in range(n):
            name = unpacker.unpack()
            if name == "kind":
                kind = unpacker.unpack()
                stamp_field = SIM_STAMP.get(kind) if isinstance(kind, str) else None
                if stamp_field is None:
                    return None
            elif stamp_field is not None and name == stamp_field:
                value = unpacker.unpack()
                return float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else None
            else:
                unpacker.skip()
    except (msgpack.UnpackException, ValueError, TypeError):  # not a msgpack map: no stamp
        return None
    return None


def _rates(stamps: dict[str, list[float]], sizes: dict[str, int], span: float,
           own: dict[str, list[float]] | None = None, counts: dict[str, int] | None = None) -> dict[str, KeyRate]:
    """Each key's rate and gaps over its recent samples (`stamps`: when each was heard, oldest first; `own`:
    the stamps they carry, used when every one carried one), and its mean size over the last window (`sizes`
    bytes in `counts` samples, by default as many as `stamps` holds).

    The rate is 1 / the mean gap, as `ros2 topic hz` gives it: a key slower than the window (a status every
    0.9 s of sim time, reported every 0.45 s of it) is not counted as one sample per window. With fewer than
    two samples it is the count over `span`."""
    table = {}
    for key, ts in stamps.items():
        carried = (own or {}).get(key, [])
        stamped = len(carried) == len(ts)
        times = carried if stamped else ts
        gaps = [b - a for a, b in zip(times, times[1:])]
        mean = sum(gaps) / len(gaps) if gaps else 0.0
        std = (sum((g - mean) ** 2 for g in gaps) / len(gaps)) ** 0.5 if gaps else 0.0
        n = (counts or {}).get(key, len(ts))
        rate = 1.0 / mean if mean > 0 else (n / span if span > 0 else 0.0)
        table[key] = KeyRate(n, rate, min(gaps, default=0.0), max(gaps, default=0.0), std,
                             sizes.get(key, 0) / n if n else 0.0, stamped and bool(gaps))
    return table


def clock_key_of(keyexprs: list[str]) -> str | None:
    """The team clock key of key expressions under one team (``protege/<team>/...``), or None."""
    for expr in keyexprs:
        parts = expr.split("/")
        if len(parts) > 2 and "*" not in parts[0] + parts[1]:
            return f"{parts[0]}/{parts[1]}/clock"
    return None


def hz(settings: ZenohSettings, keyexpr: str | list[str], *, window: float | None = None,
       duration: float | None = None, out: IO[str] = sys.stdout, stop: threading.Event | None = None,
       clock_key: str | None = None, wall: bool = False, params: ToolParams = ToolParams()) -> dict[str, float]:
    """Print each key's rate, gaps (min/max/std) and mean size every `window` seconds, for `keyexpr` (one or
    several, e.g. :func:`team_keyexprs`).

    Under a sim clock (samples on `clock_key`, by default the team's ``clock`` key) the figures are in sim
    time: under lockstep the sim runs slower than the wall clock and a wall-clock rate would mislead. The gaps
    are then between the sim times the samples carry (see SIM_STAMP), a key without them marked ``~`` (its gaps
    are between the ticks it was heard at, to a tick). `wall` forces wall time. Rates and gaps are over each
    key's last ``params.rate_samples`` samples within ``params.rate_horizon`` s (see :func:`_rates`), so a key
    slower than the window keeps its row and its rate. Returns the last rate of each key."""
    window = params.window if window is None else window
    keyexprs = [keyexpr] if isinstance(keyexpr, str) else list(keyexpr)
    stop = stop or threading.Event()
    lock = threading.Lock()
    heard: dict[str, list[tuple[float, float | None]]] = collections.defaultdict(list)  # this window's samples
    sizes: collections.Counter[str] = collections.Counter()
    history: dict[str, collections.deque[tuple[float, float | None]]] = {}  # (heard at, carried stamp) per key
    sim_t: list[float | None] = [None]
    rates: dict[str, float] = {}
    if clock_key is None:
        clock_key = clock_key_of(keyexprs)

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
        carried = None if wall else sample_stamp(sample.payload.to_bytes())
        with lock:
            heard[key].append((now(), carried if sim_t[0] is not None else None))
            sizes[key] += len(sample.payload)

    t_end = None if duration is None else time.monotonic() + duration
    with open_session(settings) as session:
        clock_sub = session.declare_subscriber(clock_key, on_clock) if clock_key and not wall else None
        subs = [session.declare_subscriber(k, on_sample) for k in keyexprs]
        with lock:
            last, last_base = now(), "wall" if wall or sim_t[0] is None else "sim"
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            stop.wait(window)
            with lock:
                t = now()
                base = "wall" if wall or sim_t[0] is None else "sim"
                snapshot, sz = dict(heard), dict(sizes)
                heard.clear()
                sizes.clear()
            span, last = t - last, t
            changed, last_base = base != last_base, base
            if changed or span < 0:  # the first sim tick came in this window, or a new sim run restarted time
                history.clear()
                continue
            for key, samples in snapshot.items():
                history.setdefault(key, collections.deque(maxlen=params.rate_samples)).extend(samples)
            for key in list(history):  # what is older than the horizon no longer says how fast the key is now
                kept = history[key]
                while kept and kept[0][0] < t - params.rate_horizon:
                    kept.popleft()
                if not kept:
                    del history[key]
            own = {k: [c for _, c in h] for k, h in history.items() if all(c is not None for _, c in h)}
            table = _rates({k: [h for h, _ in v] for k, v in history.items()}, sz, span,
                           own if base == "sim" else None,  # type: ignore[arg-type]
                           {k: len(snapshot.get(k, ())) for k in history})
            out.write(f"--- {span:.2f} s of {base} time"
                      + (f" (clock {clock_key})" if base == "sim" else "") + f", {len(table)} keys\n")
            if table:
                width = max(len(k) for k in table)
                out.write(f"{'key':{width}s} {f'Hz ({base})':>10s} {'min s':>8s} {'max s':>8s} {'std s':>8s} "
                          f"{'B/msg':>10s}\n")
            for key in sorted(table):
                r = table[key]
                rates[key] = r.rate
                mark = "~" if base == "sim" and not r.stamped and len(history[key]) > 1 else " "
                size = f"{r.size:10.0f}" if r.count else f"{'-':>10s}"
                out.write(f"{key:{width}s} {r.rate:10.1f} {r.min:8.3f}{mark}{r.max:8.3f} {r.std:8.3f} {size}\n")
            if base == "sim" and any(not r.stamped and len(history[k]) > 1 for k, r in table.items()):
                out.write("(~ no sim time in its samples: gaps between the clock ticks they were heard at)\n")
            if not table:
                out.write(f"(no samples on {' '.join(keyexprs)})\n")
            out.flush()
        for sub in subs:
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


def nodes(settings: ZenohSettings, prefix: str, *, listen: float = 5.0, out: IO[str] = sys.stdout) -> dict[str, dict]:
    """List live nodes (liveliness tokens under ``<prefix>/alive/*``) with their latest heartbeat, waiting up to
    `listen` s for every live node's status (each node sends one about every second; a busy one later)."""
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
        deadline = time.monotonic() + listen
        while time.monotonic() < deadline and not all(name in status for name in alive):
            time.sleep(0.05)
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


class PubError(ValueError):
    """A `protege pub` request that does not make a valid message (the text names the field)."""


def kind_type(kind: str) -> type[Message]:
    """The message class registered as `kind`; a PubError with a did-you-mean and the known kinds if none."""
    from ..runtime.messages import BY_KIND

    cls = BY_KIND.get(kind)
    if cls is None:
        close = difflib.get_close_matches(kind, list(BY_KIND), n=1, cutoff=0.6)
        if not close:  # a word of one kind's name ("posee" -> robot_pose), when only one kind has it
            words: dict[str, set[str]] = collections.defaultdict(set)
            for name in BY_KIND:
                for word in name.split("_"):
                    words[word].add(name)
            near = difflib.get_close_matches(kind, list(words), n=1, cutoff=0.75)
            close = sorted(words[near[0]]) if near and len(words[near[0]]) == 1 else []
        raise PubError(f"unknown kind {kind!r}" + (f"; did you mean {close[0]!r}?" if close else "")
                       + f" (known: {', '.join(sorted(BY_KIND))})")
    return cls


def build_message(kind: str, text: str) -> Message:
    """The `kind` message described by the JSON object `text`, validated by the message type's own decoder
    (so an error names the field, e.g. ``robot_pose.x: expected a number, got 'a'``). ``v`` and ``kind`` are
    filled in; a bytes field takes a hex string."""
    import dataclasses
    import typing


    cls = kind_type(kind)
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise PubError(f"not JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise PubError(f"{kind}: give a JSON object of its fields, not a {type(obj).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(obj) - names - {"v", "kind"})
    if unknown:
        raise PubError(f"{kind}.{unknown[0]}: no such field; {kind} has {', '.join(sorted(names))}")
    hints = typing.get_type_hints(cls)
    for name, value in list(obj.items()):
        if hints.get(name) is bytes and isinstance(value, str):
            try:
                obj[name] = bytes.fromhex(value)
            except ValueError:
                raise PubError(f"{kind}.{name}: bytes are given as hex, got {value!r}") from None
    required = [f.name for f in dataclasses.fields(cls)
                if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING]
    try:
        return cls.from_dict({**obj, "v": cls.VERSION, "kind": cls.KIND})
    except DecodeError as exc:  # the first bad or missing field in declaration order
        missing = [n for n in required if n not in obj]
        if "missing field" in str(exc) and missing:
            raise PubError(f"{kind}.{missing[0]}: missing (required: {', '.join(required)})") from None
        raise PubError(str(exc)) from None


def check_key(key: str, kind: str) -> str:
    """Check that `key` is one the protocol lets carry `kind` (runtime/keys.py KEY_KINDS, docs/protocol.md):
    a PubError naming the kind the key carries when it is another; for a key the protocol does not know, a
    one-line note (it may still be published: a key of the user's); "" when they match."""
    from ..runtime.keys import KEY_KINDS, LIVELINESS, key_kind

    if any(c in key for c in "*$?#") or not key.strip("/"):
        raise PubError(f"{key!r} is not a key one can publish on (no wildcards)")
    known = key_kind(key)
    if known is None:
        return f"{key} is not a key of the protocol (docs/protocol.md, Keys): published as given"
    pattern, carried = known
    if carried == LIVELINESS:
        raise PubError(f"{key} ({pattern}) is a liveliness token, not a message key: nothing is published there")
    if carried != kind:
        homes = [p for p, k in KEY_KINDS if k == kind]
        where = f"{kind} goes on {' or '.join(homes)}" if homes else f"no key of the protocol carries {kind}"
        raise PubError(f"{key} carries {carried} ({pattern} in docs/protocol.md), not {kind} ({where})")
    return ""


#: What each input-bounds reason means for a message one would publish (runtime/bounds.py, docs/protocol.md).
_REFUSED = {"not_finite": "a NaN or an infinity", "out_of_range": "a confidence outside 0..1, a heading beyond "
            "any sense or a camera frame whose size does not match its pixels", "out_of_field": "a place outside "
            "the field and its margin", "too_large": "too large", "too_many_records": "a list or map too long"}


def check_bounds(message: Message, field: FieldSpec | None = None) -> None:
    """A PubError when every node's input bounds (runtime/bounds.py) would refuse `message`, or a record of it,
    whatever its clock and history: a malformed value is refused before it is sent, not counted by every node.
    `field`: the team's (None: unknown, only the outer coordinate limit applies)."""
    from ..runtime.bounds import BoundsParams, InputBounds, Rejected, decode_bounded

    try:
        decode_bounded(type(message), message.encode())
    except Rejected as exc:
        raise PubError(f"{message.KIND}: every node would refuse it ({exc.reason}: {exc})") from None
    reasons: list[str] = []
    InputBounds(BoundsParams(), field=field).check(message, reasons.append)
    if reasons:
        what = "; ".join(f"{r}: {_REFUSED.get(r, r)}" for r in dict.fromkeys(reasons))
        raise PubError(f"{message.KIND}: every node would refuse it ({what}; docs/protocol.md, Input bounds)")


def run_field(run_dir: str | Path) -> FieldSpec | None:
    """The field the launcher handed the nodes of the run in `run_dir` (a node config's ``field`` table)."""
    import dataclasses

    for path in sorted(Path(run_dir, "config").glob("*.json")):
        try:
            table = json.loads(path.read_text()).get("field")
            if isinstance(table, dict):
                names = {f.name for f in dataclasses.fields(FieldSpec)}
                return FieldSpec(**{k: float(v) for k, v in table.items() if k in names})
        except (OSError, ValueError, TypeError, AttributeError):
            continue
    return None


def pub(settings: ZenohSettings, key: str, message: Message, *, count: int = 1, rate: float = 1.0,
        stop: threading.Event | None = None) -> int:
    """Publish `message` on `key` `count` times at `rate` Hz (with its protege encoding); returns how many."""
    stop = stop or threading.Event()
    payload = message.encode()
    sent = 0
    with open_session(settings) as session:
        publisher = session.declare_publisher(key, encoding=zenoh.Encoding(message.zenoh_encoding()))
        while sent < count and not stop.is_set():
            publisher.put(payload)
            sent += 1
            if sent < count:
                stop.wait(1.0 / rate if rate > 0 else 0.0)
        publisher.undeclare()
    return sent


# ------------------------------------------------------------------ who publishes and subscribes (keys, show)


def _socket_pids() -> dict[int, int]:
    """Loopback TCP port -> pid of the local process holding it (Linux /proc; {} elsewhere)."""
    import os
    import re

    inode_port: dict[str, int] = {}
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 9:
                inode_port[cols[9]] = int(cols[1].rsplit(":", 1)[1], 16)
    pids: dict[int, int] = {}
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                m = re.fullmatch(r"socket:\[(\d+)\]", os.readlink(f"/proc/{pid}/fd/{fd}"))
                if m and m.group(1) in inode_port:
                    pids[inode_port[m.group(1)]] = int(pid)
        except OSError:
            continue
    return pids


@dataclass
class Graph:
    """Declarations the router knows: key expression -> the sessions (zids) that declared it, and zid -> a name."""

    publishers: dict[str, list[str]] = field(default_factory=dict)
    subscribers: dict[str, list[str]] = field(default_factory=dict)
    queryables: dict[str, list[str]] = field(default_factory=dict)
    names: dict[str, str] = field(default_factory=dict)  # zid -> node name (or pid), when it could be told

    def name(self, zid: str) -> str:
        return self.names.get(zid, zid[:8])

    def who(self, table: dict[str, list[str]], key: str) -> list[str]:
        """Names of the sessions in `table` whose declaration matches `key`."""
        out: set[str] = set()
        for expr, zids in table.items():
            try:
                if zenoh.KeyExpr(expr).intersects(zenoh.KeyExpr(key)):
                    out.update(self.name(z) for z in zids)
            except Exception:
                continue
        return sorted(out)

    def of(self, node: str) -> dict[str, list[str]]:
        """What `node` declared: publishes, subscribes, serves (key expressions)."""
        zids = {z for z, n in self.names.items() if n == node}
        pick = lambda table: sorted(k for k, who in table.items() if zids & set(who))  # noqa: E731
        return {"publishes": pick(self.publishers), "subscribes": pick(self.subscribers),
                "serves": pick(self.queryables)}


def graph(session: zenoh.Session, pids: dict[int, str] | None = None, timeout: float = 2.0) -> Graph:
    """Ask the router's admin space (read-only, enabled on protege's routers) for every declaration; name each
    session by the node whose pid holds its connection (`pids`: pid -> node, from the nodes' heartbeats)."""
    g = Graph()
    links: dict[str, list[int]] = {}
    for reply in session.get("@/*/router", timeout=timeout):
        if reply.ok is None:
            continue
        try:
            info = json.loads(reply.ok.payload.to_bytes())
        except ValueError:
            continue
        for s in info.get("sessions", []):
            ports = [int(str(link.get("dst", "")).rsplit(":", 1)[-1]) for link in s.get("links", [])
                     if str(link.get("dst", "")).rsplit(":", 1)[-1].isdigit()]
            links[s.get("peer", "")] = ports
    for what, table in (("publisher", g.publishers), ("subscriber", g.subscribers), ("queryable", g.queryables)):
        for reply in session.get(f"@/*/router/{what}/**", timeout=timeout):
            if reply.ok is None:
                continue
            expr = str(reply.ok.key_expr).split(f"/router/{what}/", 1)[-1]
            try:
                who = json.loads(reply.ok.payload.to_bytes())
            except ValueError:
                continue
            table[expr] = sorted(set(who.get("clients", []) + who.get("peers", [])))
    if links:
        port_pid = _socket_pids()
        for zid, ports in links.items():
            for port in ports:
                pid = port_pid.get(port)
                if pid is not None:
                    g.names[zid] = (pids or {}).get(pid, f"pid {pid}")
                    break
    if str(session.zid()) in links:
        g.names[str(session.zid())] = "(this tool)"
    return g


def _statuses(session: zenoh.Session, prefix: str, listen: float) -> dict[str, NodeStatus]:
    status: dict[str, NodeStatus] = {}

    def on_status(sample: zenoh.Sample) -> None:
        try:
            st = NodeStatus.decode(sample.payload.to_bytes())
        except DecodeError:
            return
        status[st.node] = st

    sub = session.declare_subscriber(f"{prefix}/status/*", on_status)
    time.sleep(listen)  # heartbeats come about once a second: listening is the measurement
    sub.undeclare()
    return status


def keys(settings: ZenohSettings, prefix: str, *, listen: float = 2.0, camera: bool = False,
         out: IO[str] = sys.stdout) -> dict[str, dict[str, Any]]:
    """Live keys of a team, like `ros2 topic list -t` + `info`: kind, rate over `listen` s, publishers and
    subscribers (node names). Under a sim clock (the team's ``clock`` key ticking while it listens) the rates
    are in sim time, as `hz` gives them, else wall time; the column says which. Camera frames are not pulled
    unless `camera`: their row says so instead of a rate."""
    heard: dict[str, list[Any]] = {}
    lock = threading.Lock()
    sim: list[float | None] = [None, None]  # sim time of the first and the last clock tick heard

    def on_sample(sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        kind = str(sample.encoding).rsplit("protege.", 1)[-1].split("/")[0] if "protege." in str(sample.encoding) \
            else describe(sample.payload.to_bytes())[0]
        with lock:
            row = heard.setdefault(key, [kind, 0, 0])  # kind, samples, samples while the sim clock ran
            row[1] += 1
            if sim[0] is not None:
                row[2] += 1

    def on_clock(sample: zenoh.Sample) -> None:
        try:
            t = Clock.decode(sample.payload.to_bytes()).t
        except DecodeError:
            return
        with lock:
            if sim[0] is None or (sim[1] is not None and t < sim[1]):  # the first tick, or a new run from 0
                sim[0] = t
                for row in heard.values():
                    row[2] = 0
            sim[1] = t

    with open_session(settings) as session:
        clock_sub = session.declare_subscriber(f"{prefix}/clock", on_clock)
        subs = [session.declare_subscriber(k, on_sample) for k in team_keyexprs(prefix, camera=camera)]
        t0 = time.monotonic()
        status = _statuses(session, prefix, listen)
        span = time.monotonic() - t0
        for sub in subs + [clock_sub]:
            sub.undeclare()
        g = graph(session, {st.pid: st.node for st in status.values()})
    with lock:
        sim_span = 0.0 if sim[0] is None or sim[1] is None else sim[1] - sim[0]
        base = "sim" if sim_span > 0 else "wall"
        counted = {k: (row[0], row[2] if base == "sim" else row[1]) for k, row in heard.items()}
    team = zenoh.KeyExpr(f"{prefix}/**")
    names = set(counted) | {k for k in g.publishers if "*" not in k and team.intersects(zenoh.KeyExpr(k))}
    table: dict[str, dict[str, Any]] = {}
    for key in sorted(names):
        is_frame = key.endswith("/frame") and "/camera/" in key
        kind, n = counted.get(key, ["camera_frame" if is_frame else "(silent)", None])
        table[key] = {"kind": kind, "hz": None if n is None else round(n / (sim_span if base == "sim" else span), 1),
                      "base": base, "sampled": camera or not is_frame,
                      "publishers": g.who(g.publishers, key),
                      "subscribers": [w for w in g.who(g.subscribers, key) if w != "(this tool)"]}
    if table:
        width = max(len(k) for k in table)
        head = f"Hz ({base})"
        kind_w = max(20, *(len(row["kind"]) for row in table.values()))
        out.write(f"{'key':{width}s} {'kind':{kind_w}s} {head:>9s}  publishers -> subscribers\n")
        for key, row in table.items():
            rate = "-" if row["hz"] is None else f"{row['hz']:.1f}"
            note = "" if row["sampled"] else "  (camera, not sampled: --camera)"
            out.write(f"{key:{width}s} {row['kind']:{kind_w}s} {rate:>9s}  {','.join(row['publishers']) or '?'} -> "
                      f"{','.join(row['subscribers']) or '(none)'}{note}\n")
        if base == "sim":
            out.write(f"(rates over {sim_span:.2f} s of sim time, clock {prefix}/clock; {span:.2f} s of wall time)\n")
    else:
        out.write(f"(no keys under {prefix})\n")
    out.flush()
    return table


def resolved_config(kind: str, config: dict[str, Any]) -> dict[str, Any] | None:
    """What the node of `kind` made of `config`: its own loader's result (every default filled in) as plain
    JSON data, or None when the kind is unknown here or its loader refuses the config."""
    import dataclasses

    from ..runtime.config import ConfigError
    from .nodekinds import check_node_config, known_kinds

    if kind not in known_kinds():
        return None
    try:
        loaded = check_node_config(kind, config)
    except ConfigError:
        return None
    if dataclasses.is_dataclass(loaded) and not isinstance(loaded, type):
        loaded = dataclasses.asdict(loaded)
    try:
        return json.loads(json.dumps(loaded, default=str))  # tuples, paths, enums: as JSON shows them
    except (TypeError, ValueError):
        return None


def show(settings: ZenohSettings, prefix: str, node: str, *, listen: float = 2.0,
         config_dir: str | None = None, out: IO[str] = sys.stdout) -> dict[str, Any] | None:
    """A node like `ros2 node info` + `param`: its heartbeat (state, counters), the keys it publishes, subscribes
    to and serves, and its resolved config: what the launcher handed it (``<config_dir>/<node>.json``, the run
    folder's) as the node's own config loader reads it, every default filled in. None if the node is unknown."""
    with open_session(settings) as session:
        status = _statuses(session, prefix, listen)
        g = graph(session, {st.pid: st.node for st in status.values()})
    st = status.get(node)
    if st is None:
        out.write(f"no node {node!r} under {prefix} (live: {', '.join(sorted(status)) or 'none'})\n")
        return None
    info: dict[str, Any] = {"node": node, "role": st.role, "state": st.state, "pid": st.pid,
                            "uptime": round(st.uptime, 1), "detail": st.detail, **g.of(node),
                            "counters": dict(sorted(st.counters.items()))}
    path = Path(config_dir, f"{node}.json") if config_dir else None
    if path is not None and path.is_file():
        try:
            info["config"] = json.loads(path.read_text())
            info["config_file"] = str(path)
        except (OSError, ValueError):
            pass
    if isinstance(info.get("config"), dict):
        info["resolved_config"] = resolved_config(st.role, info["config"])
    out.write(f"{node}: {st.role}, {st.state}, pid {st.pid}, up {st.uptime:.1f} s"
              + (f" ({st.detail})" if st.detail else "") + "\n")
    for what in ("publishes", "subscribes", "serves"):
        out.write(f"  {what}:\n" + "".join(f"    {k}\n" for k in info[what]) if info[what] else f"  {what}: -\n")
    out.write("  counters:\n" + "".join(f"    {k} = {v}\n" for k, v in info["counters"].items()))
    if info.get("resolved_config") is not None:
        out.write(f"  resolved config ({info['config_file']} as the {st.role} node's loader reads it):\n")
        shown = info["resolved_config"]
    elif "config" in info:
        out.write(f"  config ({info['config_file']}; its {st.role} loader is not known here):\n")
        shown = info["config"]
    else:
        out.write(f"  config: not found ({path or 'no run folder'}: run it beside the launch's runs/latest, "
                  f"or export its PROTEGE_RUN)\n")
        shown = None
    if shown is not None:
        out.write("".join(f"    {line}\n" for line in json.dumps(shown, indent=2).splitlines()))
    out.flush()
    return info


# ------------------------------------------------------------------ the CAN protocol as a DBC file


_DBC_TYPES = {"I": (32, "+", False), "i": (32, "-", False), "H": (16, "+", False), "h": (16, "-", False),
              "B": (8, "+", False), "b": (8, "-", False), "f": (32, "-", True)}


#: The signals that carry an axis state (hardware/can_protocol.py AXIS_STATES): given a DBC value table.
_DBC_STATE_SIGNALS = ("axis_state", "requested_state")


def can_dbc(nodes: list[int] | None = None) -> str:
    """The robots' CAN protocol (hardware/can_protocol.py) as a DBC file, so cantools, SavvyCAN or a CAN
    analyser decode the frames too: one message per (node id, command), generated from the protocol's own
    table so the two never drift. `nodes`: the CAN node ids to cover (default every axis id, 0..MAX_NODE)."""
    import struct

    from protege.hardware import can_protocol

    nodes = list(range(can_protocol.MAX_NODE + 1)) if nodes is None else nodes
    lines = ['VERSION "protege"', "", "NS_ :", "", "BS_:", "", "BU_: HOST CONTROLLER", ""]
    floats: list[tuple[int, str]] = []
    for node in nodes:
        for spec in sorted(can_protocol.COMMANDS.values(), key=lambda c: c.cmd_id):
            arb = can_protocol.arbitration_id(node, spec.cmd_id)
            sender = "CONTROLLER" if spec.name in ("heartbeat", "get_encoder_estimates") else "HOST"
            lines.append(f"BO_ {arb} {spec.name}_{node}: {spec.dlc} {sender}")
            bit, names = 0, iter(spec.fields)
            for code in spec.fmt.lstrip("<"):
                if code == "x":
                    bit += 8
                    continue
                size, sign, is_float = _DBC_TYPES[code]
                name = next(names)
                if is_float:
                    floats.append((arb, name))
                    rng = "[-3.4E+038|3.4E+038]"
                else:
                    top = 2 ** size - 1 if sign == "+" else 2 ** (size - 1) - 1
                    rng = f"[{0 if sign == '+' else -top - 1}|{top}]"
                lines.append(f' SG_ {name} : {bit}|{size}@1{sign} (1,0) {rng} "" '
                             f'{"HOST" if sender == "CONTROLLER" else "CONTROLLER"}')
                bit += size
            assert bit == 8 * struct.calcsize(spec.fmt or "<"), spec.name  # the layout covers the payload
            lines.append("")
    lines.append('CM_ "protege robot CAN protocol: arbitration id = node << 5 | command '
                 '(hardware/can_protocol.py); generated by protege can-dbc";')
    lines += [f"SIG_VALTYPE_ {arb} {name} : 1;" for arb, name in floats]
    # value tables: an analyser shows an axis state by its name (closed_loop), not as 8
    states = " ".join(f'{value} "{name}"' for value, name in sorted(can_protocol.AXIS_STATES.items()))
    for node in nodes:
        for spec in sorted(can_protocol.COMMANDS.values(), key=lambda c: c.cmd_id):
            for name in spec.fields:
                if name in _DBC_STATE_SIGNALS:
                    lines.append(f"VAL_ {can_protocol.arbitration_id(node, spec.cmd_id)} {name} {states} ;")
    return "\n".join(lines) + "\n"
