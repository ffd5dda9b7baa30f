"""Fuzzing the request path (issue 42): whatever bytes a client sends, the server refuses them naming the problem,
or reads a request; never a crash, a hang, another error, or an answer later than a bound.

The frames: arbitrary msgpack structures (extension types, timestamps, bytes and int keys, deep nesting), request
maps whose values are drawn from what a request holds and from what it must not (bad dtypes, shapes, sizes, other
robots' keys), a good request truncated, bit-flipped or with bytes spliced in, and headers that declare up to 4 GB
of data the frame does not hold.
"""

from __future__ import annotations

import faulthandler
import re
import time
from datetime import timedelta

import numpy as np
import pytest

pytest.importorskip("msgpack", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("websockets", reason="the `serve` extra is not installed: pip install 'robomutual[serve]'")
pytest.importorskip("hypothesis", reason="the `dev` extra is not installed: pip install 'robomutual[dev]'")

import msgpack
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from robomutual.errors import InputError
from robomutual.serving.cli import ServeConfig
from robomutual.serving.protocol import BAD_REQUEST, KEYS, Request, RequestError, build_request
from robomutual.serving.server import PolicyServer
from robomutual.serving.stubs import StubEngine
from robomutual.serving.wire import WireError, packb, unpackb

STATE_DIM = 10  # the stub engine's
# a refusal names the problem in a line or two; one that echoes what the client sent must cut it short
MAX_MESSAGE_CHARS = 2000
DECODE_BOUND_S = 1.0  # per frame, on a loaded 2-core machine (a frame decodes in microseconds to milliseconds)
HANG_S = 60.0  # a frame still decoding after this long hangs: the run is stopped with the tracebacks
FUZZ = settings(max_examples=250, deadline=timedelta(seconds=2), database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _good_request(seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    obs = {"agentview": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
           "wrist": rng.integers(0, 256, (8, 8, 3), dtype=np.uint8),
           "state": rng.standard_normal(STATE_DIM).astype(np.float32)}
    return build_request(obs, "open the drawer", reset=True, seed=3)


GOOD_FRAME = packb(_good_request())

# --- strategies ---------------------------------------------------------------------------------------------------
# long strings are cheap to draw this way: what a client may send in place of a flag, a dtype or a key
long_text = st.integers(100, 16000).map(lambda n: "\u00e9" * (n // 2))
scalars = st.one_of(
    st.none(), st.booleans(), st.integers(min_value=-2**63, max_value=2**64 - 1), st.floats(),
    st.text(max_size=40), long_text, st.binary(max_size=64),
    st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=16)),
    st.builds(msgpack.Timestamp, st.integers(0, 2**32 - 1), st.integers(0, 999_999_999)))
keys = st.one_of(st.sampled_from(KEYS), st.text(max_size=30), long_text, st.binary(max_size=8), st.integers(-5, 5))
structures = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=6), st.dictionaries(keys, inner, max_size=6)), max_leaves=40)

DTYPES = ["|u1", "<f4", "<f8", ">f4", "<f2", "<i4", "|b1", "|O", "<c8", "|V8", "|S0", "|S4", "<U2", "f4,,",
          "(2,)f4", "<M8[D]", "<m8", "f4,i4", "", "nonsense", "<f16"]
shapes = st.lists(st.one_of(st.integers(-2, 12), st.integers(0, 2**64 - 1), st.booleans(), st.text(max_size=3),
                            long_text), max_size=36)


@st.composite
def arrays(draw) -> dict:
    """openpi's array dict, sometimes consistent (the right byte count), often not."""
    dtype = draw(st.one_of(st.sampled_from(DTYPES), st.text(max_size=12), long_text))
    shape = draw(st.one_of(st.lists(st.integers(0, 12), max_size=4), shapes))
    if draw(st.booleans()):
        try:
            size = int(np.prod([int(s) for s in shape], dtype=object)) * np.dtype(dtype).itemsize
        except Exception:  # an unreadable dtype or shape: any data will do
            size = draw(st.integers(0, 64))
        data = bytes(max(0, min(size, 4096)))
    else:
        data = draw(st.binary(max_size=64))
    obj = {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": shape}
    for field in draw(st.sets(st.sampled_from([b"data", b"dtype", b"shape"]), max_size=1)):
        obj[field] = draw(scalars)  # a field of the wrong type
    return obj


numpy_scalars = st.builds(lambda dtype, data: {b"__npgeneric__": True, b"data": data, b"dtype": dtype},
                          st.sampled_from(DTYPES), scalars)
images = st.builds(lambda h, w, c: np.zeros((h, w, c), np.uint8), st.integers(0, 9), st.integers(0, 9),
                   st.integers(1, 4))
values = st.one_of(arrays(), numpy_scalars, images, structures,
                   st.builds(lambda n, kind: np.zeros(n, kind), st.integers(0, 12), st.sampled_from(["f4", "f8", "i4"])))


def _plain(value):
    """numpy values as openpi's dicts: msgpack then packs them (arrays drawn as dicts already are)."""
    if isinstance(value, np.ndarray | np.generic):
        return msgpack.unpackb(packb(value))
    return value


@st.composite
def request_maps(draw) -> bytes:
    """A request with some keys left out, some replaced by drawn values, and other keys added."""
    msg = {k: _plain(v) for k, v in _good_request(draw(st.integers(0, 3))).items()}
    for key in draw(st.sets(st.sampled_from(sorted(msg)), max_size=3)):
        del msg[key]
    for key in draw(st.lists(st.sampled_from(KEYS), max_size=3)):
        msg[key] = _plain(draw(values))
    for key in draw(st.lists(st.text(max_size=20), max_size=3)):
        msg[key] = _plain(draw(values))
    return msgpack.packb(msg)


@st.composite
def damaged(draw) -> bytes:
    """A good request truncated, with bytes flipped, or with bytes spliced in."""
    frame = bytearray(GOOD_FRAME)
    how = draw(st.sampled_from(["truncate", "flip", "splice"]))
    at = draw(st.integers(0, len(frame)))
    if how == "truncate":
        return bytes(frame[:at])
    if how == "flip":
        for i in draw(st.lists(st.integers(0, len(frame) - 1), min_size=1, max_size=4)):
            frame[i] ^= draw(st.integers(1, 255))
        return bytes(frame)
    return bytes(frame[:at]) + draw(st.binary(min_size=1, max_size=16)) + bytes(frame[at:])


# msgpack headers whose size field follows them: (prefix byte, bytes of size); ext8/16/32 take a type byte after it
HEADERS = [(b"\xde", 2), (b"\xdf", 4), (b"\xdc", 2), (b"\xdd", 4), (b"\xc4", 1), (b"\xc5", 2), (b"\xc6", 4),
           (b"\xd9", 1), (b"\xda", 2), (b"\xdb", 4), (b"\xc7", 1), (b"\xc8", 2), (b"\xc9", 4)]


@st.composite
def huge_declared(draw) -> bytes:
    """A header declaring up to 4 GB (or 4 G elements) of which the frame holds a few bytes, at the top, under a key
    the server reads, or under one it skips."""
    prefix, width = draw(st.sampled_from(HEADERS))
    size = draw(st.one_of(st.just(2 ** (8 * width) - 1), st.integers(0, 2 ** (8 * width) - 1)))
    value = prefix + size.to_bytes(width, "big") + (b"\x01" if prefix in (b"\xc7", b"\xc8", b"\xc9") else b"")
    value += draw(st.binary(max_size=16))
    where = draw(st.sampled_from(["top", "read", "skipped"]))
    if where == "top":
        return value
    key = "observation/state" if where == "read" else "observation/joint_position"
    return b"\x81" + msgpack.packb(key) + value


@st.composite
def deep(draw) -> bytes:
    depth = draw(st.integers(1, 3000))
    level = draw(st.sampled_from([b"\x91", b"\x81\xa1k", b"\x81\xa6prompt"]))
    return b"\x81" + msgpack.packb(draw(st.sampled_from(["prompt", "other"]))) + level * depth + b"\xc0"


frames = st.one_of(structures.map(msgpack.packb), st.binary(max_size=64), request_maps(), damaged(),
                   huge_declared(), deep())


# --- properties ---------------------------------------------------------------------------------------------------
def example_each(frames: list[bytes]):
    """``@example(frame=...)`` for each of ``frames``: run every time, whatever the draws."""
    def decorate(test):
        for frame in frames:
            test = example(frame=frame)(test)
        return test
    return decorate


@pytest.fixture(scope="module")
def parse():
    """The server's own decoding (``PolicyServer._parse``: wire, then protocol), without sockets."""
    server = PolicyServer(StubEngine(state_dim=STATE_DIM), ServeConfig(port=0))
    return server._parse


def _check(parse, frame: bytes) -> Request | InputError:
    start = time.perf_counter()
    # a decoder that never returns (a loop in C code included) ends the test run with every thread's traceback,
    # rather than hanging it: hypothesis's deadline is only checked once the call returns
    faulthandler.dump_traceback_later(HANG_S, exit=True)
    try:
        result: Request | InputError = parse(frame)
    except (WireError, RequestError) as exc:  # the refusals; anything else fails the test
        result = exc
    finally:
        faulthandler.cancel_dump_traceback_later()
    elapsed = time.perf_counter() - start
    assert elapsed < DECODE_BOUND_S, f"{len(frame)} bytes took {elapsed:.2f} s"
    if isinstance(result, InputError):
        message = str(result)
        assert message.strip() and "\n" not in message, repr(message)
        assert not re.search(r"\w(Error|Exception): ?\)", message), message  # an exception named, its text empty
        assert len(message) <= MAX_MESSAGE_CHARS, f"{len(message)} characters: {message[:300]}..."
    else:
        assert result.state.shape == (STATE_DIM,) and result.agent.ndim == 3 and result.kind in ("text", "visual",
                                                                                                 "goal_image")
    return result


def _with(**values) -> bytes:
    return msgpack.packb({**{k: _plain(v) for k, v in _good_request().items()}, **values})


def _state_array(fields: dict) -> dict:
    return {b"__ndarray__": True, b"data": bytes(4 * STATE_DIM), b"dtype": "<f4", b"shape": [STATE_DIM], **fields}


# refusals the fuzzing found echoing what the client sent (over lines, or at its length): kept as fixed examples
ECHOES = [
    _with(prompt=_plain(np.zeros((2, 2, 1), np.uint8))),  # an array's repr spans lines
    _with(reset="x" * 16000), _with(seed=["x" * 16000] * 3),
    _with(**{"observation/state": _state_array({b"shape": ["x" * 16000] * 4})}),
    _with(**{"observation/state": _state_array({b"dtype": "x" * 16000})}),
    _with(**{"observation/state": {"k" * 16000: {"k" * 16000: msgpack.ExtType(1, b"")}}}),
    b"\x81" + msgpack.packb("prompt") + b"\x91" * 2000 + b"\xc0",  # msgpack's StackError has no message
]


@FUZZ
@given(frame=frames)
@example_each(ECHOES)
def test_any_frame_is_refused_naming_the_problem_or_read(parse, frame):
    _check(parse, frame)


@FUZZ
@given(frame=request_maps())
def test_request_maps_with_drawn_values(parse, frame):
    _check(parse, frame)


def test_the_good_frame_is_read(parse):
    """(So that the damaged frames above start from one that is read.)"""
    request = _check(parse, GOOD_FRAME)
    assert isinstance(request, Request) and request.reset and request.seed == 3


def test_huge_frames_of_skipped_or_refused_values_stay_within_the_bound(parse):
    """The largest frames the server takes (--max_message_mb 8): millions of elements under a key it skips or one it
    reads, and the deepest nesting msgpack allows, each answered within the bound."""
    good = _good_request()
    for frame in [packb({**good, "other": {"x": [[]] * 2_000_000}}),
                  packb({**good, "observation/state": [[]] * 2_000_000}),
                  b"\x81" + msgpack.packb("other") + b"\x91" * 8_000_000 + b"\xc0",
                  packb({**good, "other": np.zeros(8 * 2**20, np.uint8)})]:
        _check(parse, frame)


# --- over a socket ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def connection():
    from websockets.sync.client import connect

    from tests.serving.conftest import InProcessServer

    server = InProcessServer(StubEngine(state_dim=STATE_DIM))
    ws = connect(server.url, compression=None, max_size=None, legacy=True)
    unpackb(ws.recv(timeout=10))  # metadata
    yield ws
    ws.close()
    server.stop()
    assert server.error is None


@settings(max_examples=80, deadline=timedelta(seconds=10), database=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(frame=frames)
def test_each_frame_gets_one_answer_in_time_and_the_connection_goes_on(connection, frame):
    connection.send(frame)
    reply = connection.recv(timeout=5)  # one answer per frame, within the bound (a lost one times out here)
    if isinstance(reply, str):
        assert reply.startswith(BAD_REQUEST), reply[:300]  # never "server error": a refusal, naming the problem
    else:
        assert unpackb(reply)["actions"].shape == (4, STATE_DIM)
