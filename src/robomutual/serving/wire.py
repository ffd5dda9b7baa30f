"""openpi's wire format: msgpack maps whose numpy arrays are ``{b"__ndarray__": True, b"data", b"dtype", b"shape"}``.

Byte-compatible with ``openpi_client.msgpack_numpy`` (numpy scalars are ``{b"__npgeneric__": True, b"data",
b"dtype"}``), so openpi's clients and ours speak to the same server. Object, void (structured) and complex
dtypes are refused in both directions: the format never falls back to pickle, and nothing here can build a
Python object other than numbers, strings, bytes, lists, maps and plain numeric arrays.

Decoding is done in two passes (plain msgpack, then arrays) instead of openpi's ``object_hook``, so that an
error can name the key whose array is bad ("'observation/image': ...") rather than just the dtype.

A request's map is read key by key (``unpack_request``): the value of a key the server does not read (another
robot's sensors, which openpi clients send and openpi's server ignores) is skipped in place, never built, so it
costs neither memory nor the element limits below, only the time to step over its bytes.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from typing import Any

import msgpack
import numpy as np

from robomutual.errors import InputError, short_repr, short_text

_REFUSED_KINDS = {"O": "object", "V": "void/structured", "c": "complex", "M": "datetime", "m": "timedelta"}
MAX_DEPTH = 16  # maps/lists inside the request map; deeper frames are refused before Python's recursion limit
MAX_NDIM = 32  # numpy's own limit is 64
# msgpack's element limits default to the frame's length: a frame of millions of empty lists or maps then costs
# seconds and GBs to decode. A request is a map of <= 9 keys whose arrays are maps of 4 and whose only lists are
# shapes (<= MAX_NDIM); strings are keys, dtypes and a prompt (protocol.MAX_PROMPT_CHARS characters)
MAX_CONTAINER_LEN = 64
MAX_STR_BYTES = 16384
MAX_CONTAINERS = 256  # maps and lists in one frame: a request has about 2 per array


class WireError(InputError):
    """A frame that is not a valid request in openpi's msgpack-numpy format; the message names the key."""


def _check_dtype(dtype: np.dtype, where: str) -> None:
    if dtype.kind in _REFUSED_KINDS:
        raise WireError(f"{where}: dtype {dtype.str!r} ({_REFUSED_KINDS[dtype.kind]}) is refused; send plain "
                        "numeric arrays (uint8 images, float32 vectors)")


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "array")
        # a byte view of the array instead of tobytes(): msgpack packs both as the same bin, one copy fewer
        data = np.ascontiguousarray(obj).data.cast("B") if obj.size else b""
        return {b"__ndarray__": True, b"data": data, b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "scalar")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot send a {type(obj).__name__} over the wire: use numbers, strings, lists, maps, numpy arrays")


def packb(obj: Any) -> bytes:
    """Encode a map of numpy arrays, scalars and plain values as openpi's ``msgpack_numpy.packb`` does."""
    return msgpack.packb(obj, default=_pack_default)


def _dtype(raw: Any, where: str) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    if not isinstance(raw, str):
        raise WireError(f"{where}: dtype must be a numpy dtype string such as '|u1' or '<f4', got {type(raw).__name__}")
    try:
        dtype = np.dtype(raw)
    except (TypeError, ValueError, SyntaxError, OverflowError) as exc:  # "f4,," is parsed as a tuple: SyntaxError
        raise WireError(f"{where}: {short_repr(raw)} is not a numpy dtype ({type(exc).__name__}: "
                        f"{short_text(str(exc))}); send a dtype string "
                        "such as '|u1' or '<f4'") from exc
    _check_dtype(dtype, where)
    if dtype.itemsize == 0:
        raise WireError(f"{where}: dtype {short_repr(raw)} has no size (itemsize 0); send a sized dtype such as "
                        "'|u1' or '<f4'")
    return dtype


def _array(obj: dict, where: str) -> np.ndarray:
    dtype = _dtype(obj.get(b"dtype"), where)
    data, shape = obj.get(b"data"), obj.get(b"shape")
    if not isinstance(data, bytes):
        raise WireError(f"{where}: array data must be msgpack bin bytes, got {type(data).__name__}")
    if not isinstance(shape, list | tuple) or len(shape) > MAX_NDIM or not all(
            isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise WireError(f"{where}: array shape must be a list of at most {MAX_NDIM} non-negative ints, got "
                        f"{short_repr(shape, 200)}")
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise WireError(f"{where}: {len(data)} bytes of data for shape {tuple(shape)} of {dtype.str} "
                        f"(which needs {expected})")
    try:
        # read-only view of the frame's bytes: no copy on the hot path; consumers copy when they must write
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"{where}: cannot read {len(data)} bytes as {dtype.str} {tuple(shape)} "
                        f"({type(exc).__name__}: {exc})") from exc


def _scalar(obj: dict, where: str) -> np.generic:
    dtype = _dtype(obj.get(b"dtype"), where)
    value = obj.get(b"data")
    if not isinstance(value, bool | int | float):
        raise WireError(f"{where}: a numpy scalar's data must be a number, got {type(value).__name__}")
    try:
        return dtype.type(value)
    except (TypeError, ValueError, OverflowError) as exc:  # 1000 as '|u1', 1.5 as a datetime
        raise WireError(f"{where}: {value!r} is not a {dtype.str} scalar ({type(exc).__name__}: {exc})") from exc


def _path(where: str, key: Any) -> str:
    """Where a nested value is, for errors: a client's map keys may be long, and nested 16 deep."""
    if not isinstance(key, str):
        return where
    path = f"{where}/{key[:40]}"
    return path if len(path) <= 200 else "..." + path[-197:]


def _decode(value: Any, where: str, depth: int = 1) -> Any:
    if isinstance(value, dict | list) and depth > MAX_DEPTH:
        raise WireError(f"{where}: nested deeper than {MAX_DEPTH} maps/lists; a request is a flat map of named "
                        "arrays")
    if isinstance(value, dict):
        if b"__ndarray__" in value:
            return _array(value, where)
        if b"__npgeneric__" in value:
            return _scalar(value, where)
        return {k: _decode(v, _path(where, k), depth + 1) for k, v in value.items()}
    if isinstance(value, list):
        return [_decode(v, f"{where}[{i}]", depth + 1) for i, v in enumerate(value)]
    if isinstance(value, msgpack.ExtType | msgpack.Timestamp):  # msgpack decodes extension -1 as a Timestamp
        raise WireError(f"{where}: msgpack extension types (timestamps included) are refused")
    return value


def _problem(exc: Exception) -> str:
    """What msgpack found wrong, in words (its FormatError and StackError carry no message)."""
    if isinstance(exc, msgpack.StackError):
        return "it nests deeper than msgpack's decoder allows (1024 levels)"
    if isinstance(exc, msgpack.FormatError):
        return "a byte there starts no msgpack value (0xc1 is never used)"
    return f"{type(exc).__name__}: {short_text(str(exc), 200)}"


def _read_map(frame: bytes, keys: Collection[str] | None) -> tuple[dict[str, Any], list[str]]:
    """The frame's top-level map, undecoded beyond msgpack (arrays are still openpi's dicts), and the keys outside
    ``keys`` whose values were skipped unread (None: every key is read)."""
    containers = 0

    def count(value: Any) -> Any:  # msgpack calls this for every map and list it builds: a total budget
        nonlocal containers
        containers += 1
        if containers > MAX_CONTAINERS:
            raise WireError(f"the frame holds more than {MAX_CONTAINERS} maps/lists; a request is a flat map of "
                            "named arrays")
        return value

    unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=max(len(frame), 1),
                                max_map_len=MAX_CONTAINER_LEN, max_array_len=MAX_CONTAINER_LEN,
                                max_str_len=MAX_STR_BYTES, max_bin_len=len(frame), max_ext_len=len(frame),
                                object_hook=count, list_hook=count)
    unpacker.feed(frame)
    raw: dict[str, Any] = {}
    skipped: list[str] = []
    try:
        try:
            size = unpacker.read_map_header()
        except msgpack.UnpackValueError:  # the header of a value that is not a map
            raise WireError("a request must be a msgpack map of named arrays") from None
        if size > MAX_CONTAINER_LEN:  # (the header is read raw: the unpacker's own limit does not apply to it)
            raise WireError(f"the frame is not valid msgpack (a map of {size} keys exceeds max_map_len "
                            f"{MAX_CONTAINER_LEN})")
        seen: set[str] = set()
        for _ in range(size):
            key = unpacker.unpack()
            if not isinstance(key, str):
                raise WireError(f"request keys must be strings, got {key!r:.40}")
            if key in seen:
                raise WireError(f"key {key!r:.60} appears twice in the request map")
            seen.add(key)
            if keys is None or key in keys:
                raw[key] = unpacker.unpack()
            else:  # stepped over in C: no object is built, so its size and shape cost nothing but reading
                unpacker.skip()
                skipped.append(key)
    except msgpack.OutOfData:
        raise WireError("the frame is not valid msgpack (it ends inside the request map)") from None
    except WireError:
        raise
    except (ValueError, msgpack.UnpackException) as exc:  # FormatError, StackError and the limits are ValueErrors
        raise WireError(f"the frame is not valid msgpack ({_problem(exc)})") from exc
    if unpacker.tell() != len(frame):  # anything after the map (complete or not) is not one request
        raise WireError(f"the frame is not valid msgpack ({len(frame) - unpacker.tell()} bytes after the request map)")
    return raw, skipped


def unpackb(frame: bytes) -> dict[str, Any]:
    """Decode one frame: a msgpack map with string keys; arrays become read-only numpy arrays."""
    raw, _ = _read_map(frame, None)
    return {k: _decode(v, k[:40]) for k, v in raw.items()}  # depth 1: values of the request map


def unpack_request(frame: bytes, keys: Collection[str]) -> tuple[dict[str, Any], tuple[str, ...]]:
    """Decode the ``keys`` of one request frame, and name the other keys, whose values are skipped undecoded.

    Every bound holds for the keys that are read (the element limits, the nesting depth, refused dtypes and
    extension types); the skipped values only have to be well-formed msgpack within the frame.
    """
    raw, skipped = _read_map(frame, keys)
    return {k: _decode(v, k[:40]) for k, v in raw.items()}, tuple(skipped)
