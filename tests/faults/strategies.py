"""Hypothesis strategies for malformed and hostile payloads on every subscribed key.

Each strategy draws *bytes* as they would arrive from the bus, built around one wire type:

- ``raw_bytes``: anything (random bytes, empty, NUL runs);
- ``truncated``: a valid encoding of the type, cut short at a random point;
- ``wrong_types``: a valid body with one field replaced by a value of any other type;
- ``extreme``: every field well typed but hostile (NaN, ±Inf, ±1e308, huge integers, empty or
  very long lists, unprintable text);
- ``bad_envelope``: unknown schema, wrong version, missing or unknown fields, not a map;
- ``json_text``: JSON text (for keys that accept it) with the same kinds of damage.

:func:`payloads` mixes them. Timestamps going backwards are drawn by :func:`stamp_sequences`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import typing
from typing import Any

import numpy as np
from hypothesis import strategies as st

from common import codec
from drs_scan import faults

INT_MIN, INT_MAX = -(2**63), 2**64 - 1  # what msgpack can carry
HOSTILE_FLOATS = (math.nan, math.inf, -math.inf, 1e308, -1e308, 5e-324, -0.0, 1e19, -1e19)


def hostile_floats() -> st.SearchStrategy[float]:
    """Any float, biased towards NaN, infinities and extremes."""
    return st.one_of(st.sampled_from(HOSTILE_FLOATS), st.floats(allow_nan=True, allow_infinity=True))


def hostile_ints() -> st.SearchStrategy[int]:
    """Integers over msgpack's whole range, biased towards the edges and negative values."""
    edges = st.sampled_from((INT_MIN, -1, 0, 1, 2**31, 2**53 + 1, 2**63 - 1, INT_MAX))
    return st.one_of(edges, st.integers(INT_MIN, INT_MAX))


def pack_any(value: Any) -> bytes:
    """msgpack bytes of any value; numpy arrays as the codec's array extension (type 1)."""
    return faults.pack_raw(value)


def any_value() -> st.SearchStrategy[Any]:
    """Any msgpack-encodable value (nested lists and maps included)."""
    leaves = st.one_of(st.none(), st.booleans(), hostile_ints(), hostile_floats(), st.text(max_size=20),
                       st.binary(max_size=40))
    return st.recursive(leaves, lambda kids: st.one_of(st.lists(kids, max_size=5),
                                                       st.dictionaries(st.text(max_size=8), kids, max_size=4)),
                        max_leaves=12)


def _hostile_array() -> st.SearchStrategy[np.ndarray]:
    return st.lists(hostile_floats(), max_size=8).map(lambda v: np.asarray(v, np.float64))


def value_for(tp: Any) -> st.SearchStrategy[Any]:
    """A well-typed but hostile value for a field annotated ``tp``."""
    origin = typing.get_origin(tp)
    if tp is float:
        return hostile_floats()
    if tp is bool:
        return st.booleans()
    if tp is int:
        return hostile_ints()
    if tp is str:
        return st.one_of(st.text(max_size=30), st.just("x" * 10_000), st.sampled_from(("", "\x00", "idle", "scan")))
    if tp is bytes:
        return st.binary(max_size=64)
    if tp is np.ndarray:
        return _hostile_array()
    if origin is list:
        (item,) = typing.get_args(tp)
        return st.lists(value_for(item), max_size=9)
    if origin is dict:
        return st.dictionaries(st.text(max_size=10), any_value(), max_size=4)
    raise TypeError(f"no strategy for {tp!r}")


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def body_of(msg: Any) -> dict[str, Any]:
    """The field map of a message instance."""
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def pack(cls: type, body: dict[str, Any], *, schema: Any = None, version: Any = None) -> bytes:
    """msgpack bytes of ``body`` in the codec's envelope (schema and version overridable)."""
    name, ver = getattr(cls, "SCHEMA"), getattr(cls, "VERSION")  # noqa: B009 - wire types carry them
    env = {"_schema": name if schema is None else schema, "_v": ver if version is None else version}
    return pack_any({**env, **body})


def extreme(cls: type) -> st.SearchStrategy[bytes]:
    """Every field present and well typed, every value hostile."""
    hints = _hints(cls)
    fields = {f.name: value_for(hints[f.name]) for f in dataclasses.fields(cls)}
    return st.fixed_dictionaries(fields).map(lambda body: pack(cls, body))


def wrong_types(example: Any) -> st.SearchStrategy[bytes]:
    """A valid body of ``example`` with one field replaced by an arbitrary value."""
    cls = type(example)
    names = [f.name for f in dataclasses.fields(cls)]
    return st.tuples(st.sampled_from(names), any_value()).map(
        lambda nv: pack(cls, {**body_of(example), nv[0]: nv[1]}))


def truncated(example: Any) -> st.SearchStrategy[bytes]:
    """A valid encoding of ``example`` cut short (never the whole message)."""
    data = codec.encode(example)
    return st.integers(0, len(data) - 1).map(lambda n: data[:n])


def bad_envelope(example: Any) -> st.SearchStrategy[bytes]:
    """Right fields, wrong wrapping: unknown schema or version, missing/unknown field, not a map."""
    cls, body = type(example), body_of(example)
    names = sorted(body)
    return st.one_of(
        st.text(max_size=20).map(lambda s: pack(cls, body, schema=s)),
        any_value().map(lambda v: pack(cls, body, version=v)),
        st.sampled_from(names).map(lambda n: pack(cls, {k: v for k, v in body.items() if k != n})),
        st.text(min_size=1, max_size=10).map(lambda n: pack(cls, {**body, "x_" + n: 1})),
        any_value().map(pack_any),
    )


def json_text(example: Any) -> st.SearchStrategy[bytes]:
    """JSON text as a person might type it: valid, with a wrong-typed field, or broken."""
    body = codec.to_jsonable(example)
    names = [k for k in body if k != "_schema"]

    def dump(obj: Any) -> bytes:
        return json.dumps(obj, default=repr).encode()

    return st.one_of(
        st.just(dump(body) + b"\n"),
        st.tuples(st.sampled_from(names), st.one_of(st.none(), st.text(max_size=8), st.integers(),
                                                     st.floats(allow_nan=False), st.lists(st.integers()))).map(
            lambda nv: dump({**body, nv[0]: nv[1]})),
        st.integers(1, max(2, len(dump(body)) - 1)).map(lambda n: dump(body)[:n]),
        st.sampled_from((b"{", b"{}", b"[1, 2]", b'{"start": [1e999, 2]}', b'{"engage": "yes"}', b"null",
                         b'{"_schema": "drs.Nope"}', b"\xff\xfe{")),
    )


def payloads(example: Any, *, text: bool = False) -> st.SearchStrategy[bytes]:
    """Malformed or hostile payloads around the wire type of ``example`` (see the module doc)."""
    cls = type(example)
    kinds = [st.binary(max_size=200), truncated(example), wrong_types(example), extreme(cls), bad_envelope(example)]
    if text:
        kinds.append(json_text(example))
    return st.one_of(kinds)


def stamp_sequences(min_size: int = 2, max_size: int = 12) -> st.SearchStrategy[list[int]]:
    """Robot-time stamps (ns) in any order: backwards steps, repeats, huge jumps and negatives."""
    step = st.one_of(st.integers(-2_000_000_000, 2_000_000_000), st.sampled_from((0, -1, -(10**12), 10**15)))
    start = st.one_of(st.integers(0, 10**10), st.sampled_from((0, -5, 2**62)))
    return st.tuples(start, st.lists(step, min_size=min_size - 1, max_size=max_size - 1)).map(
        lambda s: [s[0] + sum(s[1][:i]) for i in range(len(s[1]) + 1)])
