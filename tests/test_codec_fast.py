"""Issue #20: the generated fast decoder (runtime/messages.py) accepts only what the checked decoder accepts, and
gives the same message; on anything else the checked decoder decides, so errors are named as before.

Every registered kind (the catalogue and the ones registered elsewhere: IR packets, CAN frames, robot statuses) is
built from its own type hints with random values, then mutated field by field and record by record.
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import math
import pkgutil
import random
import typing
from typing import Any

import msgpack
import pytest

import protege
from protege.runtime.messages import BY_KIND, DecodeError, _Bad, _fast_decoder, _record_decoder, _Slow

for _info in pkgutil.walk_packages(protege.__path__, "protege."):  # register every kind, wherever it is defined
    if _info.name.split(".")[1] in ("runtime", "agents", "vision_server", "hardware", "sim"):
        importlib.import_module(_info.name)

KINDS = sorted(BY_KIND)
ODD_VALUES: tuple[Any, ...] = (None, True, 0, 3, -1.5, math.nan, "x", b"\x00", [], [1], {}, {"a": 1})


def _value(hint: Any, rng: random.Random, depth: int = 0) -> Any:
    """A random valid value of `hint`, as msgpack would hand it back (records as maps)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is float:
        return rng.choice([rng.uniform(-5, 5), rng.randint(-3, 3)])  # an int is a valid float
    if hint is int:
        return rng.randint(-10, 10 ** 6)
    if hint is bool:
        return rng.random() < 0.5
    if hint is str:
        return rng.choice(["", "tank", "main", "ß"])
    if hint is bytes:
        return bytes(rng.randrange(256) for _ in range(rng.randint(0, 4)))
    if hint is Any:
        return rng.choice([1, "a", [1, 2], {"k": [0.5, 1]}])
    if origin is list:
        return [_value(args[0], rng, depth + 1) for _ in range(rng.randint(0, 3 if depth < 2 else 1))]
    if origin is dict:
        return {_value(args[0], rng, depth + 1): _value(args[1], rng, depth + 1) for _ in range(rng.randint(0, 2))}
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        return _value(rng.choice(args), rng, depth) if args else None
    if dataclasses.is_dataclass(hint):
        return _record(hint, rng, depth + 1)
    raise TypeError(hint)


def _record(cls: type, rng: random.Random, depth: int = 0) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: _value(hints[f.name], rng, depth) for f in dataclasses.fields(cls)}


def _mutations(obj: Any, rng: random.Random):
    """`obj` with one thing changed: a field gone, a value of another type, the same inside nested records."""
    if isinstance(obj, dict):
        for key in list(obj):
            yield {k: v for k, v in obj.items() if k != key}
            for odd in rng.sample(ODD_VALUES, 4):
                yield {**obj, key: odd}
            for inner in _mutations(obj[key], rng):
                yield {**obj, key: inner}
        yield {**obj, "unknown_field": 1}  # ignored by both
    elif isinstance(obj, list) and obj:
        i = rng.randrange(len(obj))
        for inner in _mutations(obj[i], rng):
            yield obj[:i] + [inner] + obj[i + 1:]
        yield obj + [rng.choice(ODD_VALUES)]


def _outcome(decoder, obj: Any) -> tuple[str, str]:
    try:
        return "ok", _typed_repr(decoder(copy.deepcopy(obj)))  # a copy: an adopting decoder changes its map
    except (_Slow, _Bad, DecodeError) as exc:
        return "refused", type(exc).__name__


def _typed_repr(value: Any) -> str:
    """repr that tells 1 from 1.0 inside records (dataclass equality does not)."""
    if dataclasses.is_dataclass(value):
        inner = ", ".join(f"{f.name}={_typed_repr(getattr(value, f.name))}" for f in dataclasses.fields(value))
        return f"{type(value).__name__}({inner})"
    if isinstance(value, list):
        return "[" + ", ".join(_typed_repr(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_typed_repr(k)}: {_typed_repr(v)}" for k, v in value.items()) + "}"
    return f"{type(value).__name__}:{value!r}"


@pytest.mark.parametrize("adopt", [False, True], ids=["copying", "adopting"])
@pytest.mark.parametrize("kind", KINDS)
def test_the_fast_decoder_takes_a_subset_of_what_the_checked_one_takes_and_gives_the_same(kind, adopt):
    cls = BY_KIND[kind]
    fast, checked = _fast_decoder(cls, adopt), _record_decoder(cls)
    rng = random.Random(kind)
    fast_taken = 0
    for _ in range(20):
        base = _record(cls, rng)
        for obj in [base, *_mutations(base, rng)]:
            message = {"v": cls.VERSION, "kind": cls.KIND, **obj}  # what an adopting decoder is handed
            f, c = _outcome(fast, message if adopt else obj), _outcome(checked, obj)
            if f[0] == "ok":
                fast_taken += 1
                assert c == f, (kind, obj)  # accepted by both, the very same message
            else:
                assert f[1] == "_Slow", (kind, obj)  # the fast path never names a problem itself
            # and whole payloads: what a node decodes is what the checked decoder makes of the same map
            payload = msgpack.packb(message, use_bin_type=True)
            unpack = lambda data: msgpack.unpackb(data, raw=False)  # noqa: E731
            assert _outcome(lambda _: cls.from_payload(payload, unpack), None) == _outcome(cls.from_dict, message)
    assert fast_taken > 0  # a whole message of every kind goes the fast way


@pytest.mark.parametrize("kind", KINDS)
def test_a_message_through_its_own_codec_is_unchanged_and_errors_still_name_the_field(kind):
    cls = BY_KIND[kind]
    message = checked = _record_decoder(cls)(_record(cls, random.Random(1)))
    assert cls.decode(message.encode()) == checked
    first = dataclasses.fields(cls)[0].name
    bad = {**msgpack.unpackb(message.encode(), raw=False), first: object.__class__}  # a type msgpack never makes
    with pytest.raises(DecodeError, match=f"{kind}.{first}: expected"):
        cls.from_dict(bad)


@pytest.mark.parametrize("kind", KINDS)
def test_encode_gives_the_bytes_of_the_plain_packb_it_replaces(kind):
    from protege.runtime.messages import _record_to_map

    cls = BY_KIND[kind]
    rng = random.Random(kind)
    for _ in range(20):
        message = _record_decoder(cls)(_record(cls, rng))
        plain = msgpack.packb({"v": cls.VERSION, "kind": cls.KIND, **message.__dict__}, use_bin_type=True,
                              default=_record_to_map)
        assert message.encode() == plain
    with pytest.raises(TypeError):  # what msgpack cannot encode still says so, and the next message encodes
        dataclasses.replace(message, **{dataclasses.fields(cls)[0].name: object()}).encode()
    assert message.encode() == plain
