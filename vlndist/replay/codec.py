"""The msgpack building blocks of the replay's formats: numpy arrays as ``[dtype, shape, raw bytes]``, the
RNG state, and a checksummed envelope. No pickle anywhere: a record or snapshot is plain msgpack that any
language can read, and every decoder names the field it could not accept (DESIGN principle 5)."""

from __future__ import annotations

import math
import zlib

import msgpack
import numpy as np


def pack_array(a: np.ndarray) -> list:
    """``[dtype.str, shape, bytes]``: little-endian fixed-width dtypes only, C order."""
    a = np.ascontiguousarray(a)
    return [a.dtype.str, list(a.shape), a.tobytes()]


def unpack_array(value, field: str, dtype: str, ndim: int | None = None, where: str = "") -> np.ndarray:
    """The array encoded by :func:`pack_array`, checked against the expected ``dtype`` (``"<i2"``, ``"|u1"``
    ...) and number of dimensions; any mismatch raises a ValueError naming ``where`` and ``field``."""

    def bad(msg):
        raise ValueError(f"{where}field {field!r}: {msg}")

    if not isinstance(value, (list, tuple)) or len(value) != 3:
        bad(f"expected [dtype, shape, bytes], got {type(value).__name__}")
    dt, shape, raw = value
    if dt != dtype:
        bad(f"dtype {dt!r}, expected {dtype!r}")
    if not isinstance(shape, (list, tuple)) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                       for s in shape):
        bad(f"shape {shape!r:.60} is not a list of non-negative ints")
    if ndim is not None and len(shape) != ndim:
        bad(f"shape {list(shape)!r:.60} has {len(shape)} dimensions, expected {ndim}")
    if not isinstance(raw, (bytes, bytearray)):
        bad(f"data is {type(raw).__name__}, expected bytes")
    n = math.prod(shape)  # Python ints: a hostile shape cannot wrap around to a small size
    itemsize = np.dtype(dtype).itemsize
    if len(raw) != n * itemsize:
        bad(f"{len(raw)} bytes for shape {list(shape)} of {dtype} (expected {n * itemsize})")
    # a copy: the result owns writable memory instead of pinning (and aliasing) the message buffer
    return np.frombuffer(raw, dtype=dtype).reshape(shape).copy()


def rng_state(rng: np.random.Generator) -> dict:
    """PCG64's state with its 128-bit integers as decimal strings (msgpack ints stop at 64 bits)."""
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"only PCG64 generators can be snapshotted, got {st['bit_generator']}")
    return {"bit_generator": "PCG64", "state": str(st["state"]["state"]), "inc": str(st["state"]["inc"]),
            "has_uint32": int(st["has_uint32"]), "uinteger": int(st["uinteger"])}


def rng_from_state(value, where: str = "") -> np.random.Generator:
    try:
        if value["bit_generator"] != "PCG64":
            raise ValueError(f"bit generator {value['bit_generator']!r}")
        bg = np.random.PCG64()
        bg.state = {"bit_generator": "PCG64",
                    "state": {"state": int(value["state"]), "inc": int(value["inc"])},
                    "has_uint32": int(value["has_uint32"]), "uinteger": int(value["uinteger"])}
    except (KeyError, TypeError, ValueError, OverflowError) as e:
        raise ValueError(f"{where}field 'rng': not a PCG64 state ({type(e).__name__}: {e})") from None
    return np.random.Generator(bg)


MAGIC = "vlndist-replay"


def seal(kind: str, version: int, body: dict) -> bytes:
    """``{magic, kind, version, crc32, body}`` with the body packed once more as bytes, so the checksum
    covers exactly the bytes that are decoded (a flipped bit anywhere is an error, never a wrong value)."""
    payload = msgpack.packb(body, use_bin_type=True)
    return msgpack.packb({"magic": MAGIC, "kind": kind, "version": version,
                          "crc32": zlib.crc32(payload), "body": payload}, use_bin_type=True)


def unseal(data: bytes, kind: str, version: int, where: str = "") -> dict:
    """The body of :func:`seal`'s envelope, after checking magic, kind, version and checksum."""
    outer = loads(data, where)
    if not isinstance(outer, dict) or outer.get("magic") != MAGIC:
        raise ValueError(f"{where}field 'magic': not a {MAGIC} {kind} (got {type(outer).__name__})")
    if outer.get("kind") != kind:
        raise ValueError(f"{where}field 'kind': {outer.get('kind')!r}, expected {kind!r}")
    if outer.get("version") != version:
        raise ValueError(f"{where}field 'version': {outer.get('version')!r}, this code reads {version}")
    payload = outer.get("body")
    if not isinstance(payload, bytes):
        raise ValueError(f"{where}field 'body': missing or not bytes")
    if outer.get("crc32") != zlib.crc32(payload):
        raise ValueError(f"{where}field 'crc32': checksum mismatch (the body is corrupt)")
    body = loads(payload, where + "body: ")
    if not isinstance(body, dict):
        raise ValueError(f"{where}field 'body': expected a map, got {type(body).__name__}")
    return body


def loads(data, where: str = ""):
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ValueError(f"{where}expected bytes, got {type(data).__name__}")
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=True)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError, OverflowError) as e:
        raise ValueError(f"{where}not valid msgpack ({type(e).__name__}: {e})") from None


# what a malformed (but well-sealed) state can make a loader raise besides ValueError: decoders turn these
# into a ValueError naming the source (:func:`malformed_as_value_error`)
MALFORMED = (TypeError, OverflowError, KeyError, IndexError, AttributeError, MemoryError, RecursionError,
             ZeroDivisionError)


def malformed_as_value_error(where: str, load, *args):
    """``load(*args)``; any error of :data:`MALFORMED` raised as a ValueError starting with ``where``, so a
    decoder's callers catch one type for every malformed input."""
    try:
        return load(*args)
    except MALFORMED as e:
        raise ValueError(f"{where}malformed content ({type(e).__name__}: {str(e)[:200]})") from None


def require(m: dict, key: str, types, where: str = "", label: str | None = None):
    """``m[key]`` checked to be an instance of ``types`` (bool is not accepted as an int); errors name
    ``label`` (default: the key)."""
    label = key if label is None else label
    if not isinstance(m, dict) or key not in m:
        raise ValueError(f"{where}field {label!r}: missing")
    v = m[key]
    ok = isinstance(v, types) and not (isinstance(v, bool) and bool not in _as_tuple(types))
    if not ok:
        names = "/".join(t.__name__ for t in _as_tuple(types))
        raise ValueError(f"{where}field {label!r}: expected {names}, got {type(v).__name__} {v!r:.40}")
    return v


def _as_tuple(types):
    return types if isinstance(types, tuple) else (types,)
