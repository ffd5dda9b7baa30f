"""Wire format: byte-compatible with openpi's msgpack_numpy, refuses what could not be plain numbers, names keys."""

from __future__ import annotations

import functools

import numpy as np
import pytest

pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")

import msgpack

from robomutual.serving.protocol import (
    GOAL_FIRST,
    KEYS,
    OBS_IMAGE,
    OBS_STATE,
    PROMPT,
    RequestError,
    build_request,
    parse_request,
)
from robomutual.serving.wire import WireError, packb, unpack_request, unpackb


# openpi_client/msgpack_numpy.py (openpi-client 0.1.2), verbatim apart from names: the format to match
def _openpi_pack_array(obj):
    if (isinstance(obj, (np.ndarray, np.generic))) and obj.dtype.kind in ("V", "O", "c"):
        raise ValueError(f"Unsupported dtype: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def _openpi_unpack_array(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


openpi_packb = functools.partial(msgpack.packb, default=_openpi_pack_array)
openpi_unpackb = functools.partial(msgpack.unpackb, object_hook=_openpi_unpack_array)

MESSAGE = {"observation/image": np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3),
           "observation/state": np.linspace(-1, 1, 5, dtype=np.float32), "prompt": "open the drawer",
           "reset": np.bool_(True), "seed": np.int64(7), "nested": {"x": np.zeros((0, 2), np.float64), "n": [1, 2.5]},
           # a strided big-endian view and a 0-d array: packed from a byte view of the data, not tobytes()
           "strided": np.arange(12, dtype=">i4").reshape(3, 4)[:, ::2], "zero_d": np.array(3.5, np.float32)}


def _same(a, b):
    if isinstance(a, dict):
        assert set(a) == set(b)
        for k in a:
            _same(a[k], b[k])
    elif isinstance(a, np.ndarray | np.generic):
        assert type(a) is type(b) and a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)
    else:
        assert a == b and type(a) is type(b)


def test_bytes_equal_openpis_and_each_side_reads_the_other():
    ours = packb(MESSAGE)
    assert ours == openpi_packb(MESSAGE)
    _same(unpackb(ours), MESSAGE)
    _same(openpi_unpackb(ours), MESSAGE)  # what an openpi client makes of our replies


@pytest.mark.parametrize("value", [np.array([object()], dtype=object), np.array([1 + 2j]),
                                   np.zeros(2, dtype=[("a", "<i4")]), np.complex64(1j),
                                   np.array(["2026-12-15"], dtype="datetime64[D]")])
def test_object_complex_and_void_are_refused_when_packing(value):
    with pytest.raises(WireError, match="refused"):
        packb({"x": value})


def _array_frame(key, dtype, data=b"\x00" * 8, shape=(1,)):
    return msgpack.packb({key: {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}})


@pytest.mark.parametrize(("dtype", "kind"), [("|O", "object"), ("<c8", "complex"), ("|V8", "void")])
def test_object_complex_and_void_frames_are_refused_naming_the_key(dtype, kind):
    with pytest.raises(WireError, match=rf"'?observation/image'?: dtype .* \({kind}"):
        unpackb(_array_frame("observation/image", dtype))


def _deep(depth):
    value = 0
    for _ in range(depth):
        value = [value]
    return value


@pytest.mark.parametrize(("frame", "message"), [
    (b"\xc1\x00", "must be a msgpack map"),
    (msgpack.packb([1, 2]), "must be a msgpack map"),
    (msgpack.packb({1: 2}), "request keys must be strings, got 1"),
    (msgpack.packb({b"observation": 2}), "keys must be strings"),
    (msgpack.packb({"a": 1}) + b"\x01", "not valid msgpack"),
    (_array_frame("observation/state", "<f4", data=b"\x00" * 6, shape=(2,)), "observation/state: 6 bytes .* needs 8"),
    (_array_frame("observation/state", "not-a-dtype"), "observation/state: 'not-a-dtype' is not a numpy dtype"),
    (_array_frame("observation/state", "<f4", shape=(-1,)), "observation/state: array shape"),
    (msgpack.packb({"x": msgpack.ExtType(1, b"p")}), "x: msgpack extension types .* are refused"),
    (msgpack.packb({"x": msgpack.Timestamp(1)}), "x: msgpack extension types .timestamps included. are refused"),
    (b"", "ends inside the request map"),
    (b"\xde", "ends inside the request map"),
    (b"\x92\x01", "must be a msgpack map"),
    (msgpack.packb({"a": 1}) + b"\x92", "1 bytes after the request map"),  # truncated trailing data too
    (b"\x82\xa1a\x01\xa1a\x01", "key 'a' appears twice"),
    (msgpack.packb({"observation/state": [[[[]] * 60] * 60] * 2}), "more than 256 maps/lists"),  # nested: 7k lists
    (msgpack.packb({"x": [[]] * 65}), "not valid msgpack .*65 exceeds max_array_len"),
    (msgpack.packb({"x": [{}] * 65}), "not valid msgpack .*exceeds max_array_len"),
    (msgpack.packb({"prompt": "x" * 16385}), "not valid msgpack .*exceeds max_str_len"),
    (_array_frame("observation/state", "|S0", data=b""), "observation/state: dtype '|S0' has no size"),
    (_array_frame("observation/state", "f4,,"), "observation/state: 'f4,,' is not a numpy dtype"),
    (_array_frame("observation/state", "<f4", data=b"\x00" * 4, shape=(True,)), "observation/state: array shape"),
    (_array_frame("observation/state", "<f4", data=b"", shape=[1] * 33), "at most 32"),
    (msgpack.packb({"seed": {b"__npgeneric__": True, b"data": 1000, b"dtype": "|u1"}}),
     "seed: 1000 is not a |u1 scalar"),
    (msgpack.packb({"nested": _deep(40)}), "nested.*: nested deeper than 16"),
    (msgpack.packb({"nested": _deep(1000)}), "more than 256 maps/lists"),  # beyond Python's recursion limit
])
def test_malformed_frames_say_what_is_wrong(frame, message):
    with pytest.raises(WireError, match=message):
        unpackb(frame)


def _good(**over):
    msg = build_request({"agentview": np.zeros((8, 8, 3), np.uint8), "wrist": np.zeros((8, 8, 3), np.uint8),
                         "state": np.zeros(4, np.float32)}, "go")
    msg.update(over)
    return {k: v for k, v in msg.items() if v is not None}


@pytest.mark.parametrize(("msg", "message"), [
    (_good(**{OBS_STATE: None}), "missing key 'observation/state'"),
    (_good(**{OBS_IMAGE: np.zeros((8, 8), np.uint8)}), r"'observation/image' must be uint8 \(H, W, 3\).*\(8, 8\)"),
    (_good(**{OBS_IMAGE: np.zeros((8, 8, 3), np.float32)}), "'observation/image' must be uint8 .*float32"),
    (_good(**{OBS_IMAGE: np.zeros((3, 8, 8), np.uint8)}), "'observation/image' .*transpose"),
    (_good(**{OBS_STATE: np.zeros(5, np.float32)}), r"'observation/state' must have shape \(4,\)"),
    (_good(**{OBS_STATE: np.zeros(4, np.int32)}), "'observation/state' must be a float32"),
    (_good(**{PROMPT: None}), "no prompt"),
    (_good(**{PROMPT: ""}), "'prompt' must be a non-empty string"),
    (_good(**{PROMPT: "open the drawer " * 63}), "'prompt' has 1008 characters; at most 1000"),
    (_good(**{GOAL_FIRST: np.zeros((8, 8, 3), np.uint8)}), "several prompts"),
    (_good(**{PROMPT: None, GOAL_FIRST: np.zeros((8, 8, 3), np.uint8)}), "missing key 'goal/last_image'"),
    (_good(seed=3), "'seed' is read only when a request starts an episode"),
    (_good(reset=1), "'reset' must be a bool"),
    (_good(**{OBS_STATE: np.array([0, np.nan, 0, np.inf], np.float32)}), r"'observation/state' has NaN or inf at index \[1, 3\]"),
    (_good(**{OBS_STATE: np.array([0, 1e300, 0, 0], np.float64)}), r"'observation/state' has NaN or inf at index \[1\]"),
    # a misspelt key is not read, and the refusal for the key it should have been names it
    (_good(**{"observation/wrist": np.zeros(1), OBS_STATE: None}),
     r"missing key 'observation/state'.*other keys, 'observation/wrist', are not read"),
])
def test_bad_requests_name_the_key(msg, message):
    with pytest.raises(RequestError, match=message):
        parse_request(unpackb(packb(msg)), state_dim=4)


def test_a_good_request_survives_the_wire():
    obs = {"agentview": np.full((8, 6, 3), 3, np.uint8), "wrist": np.zeros((4, 4, 3), np.uint8),
           "state": np.arange(4, dtype=np.float64)}
    request = parse_request(unpackb(packb(build_request(obs, "go", reset=True, seed=9))), state_dim=4)
    assert request.kind == "text" and request.text == "go" and request.reset and request.seed == 9
    assert request.state.dtype == np.float32 and np.array_equal(request.state, obs["state"])
    assert np.array_equal(request.agent, obs["agentview"]) and request.wrist.shape == (4, 4, 3)


# what openpi clients of other robots send beside our keys (DROID's and ALOHA's observation layouts)
OTHER_ROBOTS = {"observation/exterior_image_1_left": np.zeros((8, 8, 3), np.uint8),
                "observation/joint_position": np.zeros(7, np.float64),
                "images": {"cam_high": np.zeros((4, 4, 3), np.uint8), "cam_low": np.zeros((4, 4, 3), np.uint8)},
                "calibration": list(range(100))}  # more elements than a request's list may hold


def test_unknown_keys_are_read_as_absent_and_named():
    plain = _good()
    frame = packb({**OTHER_ROBOTS, **plain})
    msg, skipped = unpack_request(frame, KEYS)
    assert set(msg) == set(plain) and set(skipped) == set(OTHER_ROBOTS)
    request = parse_request(msg, state_dim=4, ignored=skipped)
    alone = parse_request(unpackb(packb(plain)), state_dim=4)
    assert request.ignored == tuple(sorted(OTHER_ROBOTS)) and alone.ignored == ()
    for name in ("agent", "wrist", "state"):
        assert np.array_equal(getattr(request, name), getattr(alone, name))
    assert (request.kind, request.text, request.reset, request.seed) == (alone.kind, alone.text, alone.reset,
                                                                         alone.seed)
    # a fully decoded map (the in-process path) ignores them too
    assert parse_request({**plain, "observation/joint_position": 0}, state_dim=4).ignored == (
        "observation/joint_position",)


@pytest.mark.parametrize("value", [
    msgpack.packb([[]] * 65),  # beyond max_array_len
    msgpack.packb([[[[]] * 60] * 60] * 2),  # 7k lists: beyond the frame's 256 maps/lists
    msgpack.packb(msgpack.ExtType(1, b"p")),  # an extension type
    b"\xdb\x00\x00\x00\x02\xff\xfe",  # a str that is not UTF-8
    b"\x91" * 1000 + b"\x00",  # nested 1000 deep
])
def test_an_unknown_keys_value_is_skipped_not_decoded(value):
    frame = b"\x82" + msgpack.packb("nonsense") + value + msgpack.packb(OBS_STATE) + packb(np.zeros(4, np.float32))
    with pytest.raises(WireError):
        unpackb(frame)  # decoded, the value is refused: so below it was never decoded
    msg, skipped = unpack_request(frame, KEYS)
    assert skipped == ("nonsense",) and set(msg) == {OBS_STATE}


def test_an_unknown_value_costs_no_memory_beyond_the_frame():
    import tracemalloc

    frame = packb({**_good(), "observation/point_cloud": np.zeros(8 * 2**20, np.uint8)})

    def peak(decode) -> int:
        tracemalloc.start()
        try:
            decode(frame)
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()

    # the unpacker copies the frame once (msgpack's buffer); decoding the value would copy its 8 MB again
    assert peak(lambda f: unpack_request(f, KEYS)) < 1.25 * len(frame)
    assert peak(unpackb) > 1.9 * len(frame)  # (so the measure does see a copy of the value)


@pytest.mark.parametrize(("value", "message"), [
    (b"\xc1", "starts no msgpack value"),
    (b"\xc6\xff\xff\xff\xff\x00", "ends inside the request map"),  # declares 4 GB of bin, holds 1 byte
    (b"\x91" * 2000 + b"\x00", "deeper than msgpack's decoder allows"),
])
def test_an_unknown_value_must_still_be_msgpack(value, message):
    frame = b"\x81" + msgpack.packb("nonsense") + value
    with pytest.raises(WireError, match=message):
        unpack_request(frame, KEYS)


def test_the_bounds_hold_for_the_keys_that_are_read():
    for value, message in [([[]] * 65, "exceeds max_array_len"), ({"x": msgpack.ExtType(1, b"p")}, "extension"),
                           (_deep(40), "nested deeper than 16")]:
        with pytest.raises(WireError, match=message):
            unpack_request(msgpack.packb({OBS_STATE: value, "other": 1}), KEYS)
    with pytest.raises(WireError, match="key 'other' appears twice"):
        unpack_request(b"\x82\xa5other\x01\xa5other\x02", KEYS)  # unread keys may not repeat either


def test_a_frame_of_millions_of_empty_lists_is_refused_without_decoding_them():
    frame = msgpack.packb({"x": [[]] * 3_000_000})  # 3 MB that msgpack's default limits would build 3 M lists from
    with pytest.raises(WireError, match="exceeds max_array_len"):
        unpackb(frame)
    frame = msgpack.packb({f"k{i}": 0 for i in range(100_000)})
    with pytest.raises(WireError, match="exceeds max_map_len"):
        unpackb(frame)


def test_a_single_view_policy_takes_requests_without_a_wrist_image():
    obs = {"agentview": np.full((8, 6, 3), 3, np.uint8), "state": np.zeros(4, np.float32)}
    msg = unpackb(packb(build_request(obs, "go")))
    with pytest.raises(RequestError, match="missing key 'observation/wrist_image'"):
        parse_request(msg, state_dim=4)
    request = parse_request(msg, state_dim=4, wrist_view=False)
    assert request.wrist is None and np.array_equal(request.agent, obs["agentview"])
