"""What a request to ``robomutual serve`` holds, and how it is checked (no torch here: clients import this).

A request is one msgpack map (``serving.wire``) per control step:

    observation/image        uint8 (H, W, 3)  agent view, any size (the server resizes to the policy's)
    observation/wrist_image  uint8 (H, W, 3)  wrist camera (may be left out for a single-view policy)
    observation/state        float (state_dim,), sent as float32 (other float widths are cast to float32); finite
    and exactly one prompt:
    prompt                   str: a text instruction
    goal/first_image + goal/last_image   uint8 (H, W, 3): a demonstration's first and last frame (VisualPrompt)
    goal/image               uint8 (H, W, 3): a picture of the desired end state; the start frame is the
                             episode's first observation/image (see ``reset``)
    optional:
    reset                    bool: this observation starts a new episode (default false)
    seed                     int >= 0: the new episode's noise seed (only with reset; default the server's --seed)

Any other key is ignored, as openpi's server ignores what its policy does not read (openpi clients send their own
robot's sensors): the server skips its value undecoded and logs the names once per connection (once a minute per host and key set). A refusal for a
missing key names the ignored ones, so a misspelt key is still found.

Episodes: a connection's first request starts an episode, and so does every request with ``reset: true``.
Starting an episode re-seeds the connection's noise generator (as ``Policy.reset`` does in process) and
records that request's observation/image as the start frame of ``goal/image`` prompts. openpi's clients
never send ``reset``: each of their connections is one episode.

The reply is a map: ``actions`` float32 (chunk, action_dim), ``server_timing`` {infer_ms, queue_ms,
batch_size}, ``prompt_cached`` (whether the prompt's embedding came from the cache). An error is a TEXT
frame (openpi's client raises it as RuntimeError) starting with one of the prefixes below; the connection
stays open.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from robomutual.errors import InputError, short_repr

PROTOCOL_VERSION = 1

OBS_IMAGE, OBS_WRIST, OBS_STATE = "observation/image", "observation/wrist_image", "observation/state"
PROMPT, GOAL_FIRST, GOAL_LAST, GOAL_IMAGE = "prompt", "goal/first_image", "goal/last_image", "goal/image"
RESET, SEED = "reset", "seed"
KEYS = (OBS_IMAGE, OBS_WRIST, OBS_STATE, PROMPT, GOAL_FIRST, GOAL_LAST, GOAL_IMAGE, RESET, SEED)
PROMPT_KINDS = {"text": (PROMPT,), "visual": (GOAL_FIRST, GOAL_LAST), "goal_image": (GOAL_IMAGE,)}

# The text towers read at most 64 (MiniLM) or 77 (CLIP) tokens, a few hundred characters; a longer prompt is refused
# before the pure-Python tokenizer spends the inference thread on it (and before the prompt cache keeps it)
MAX_PROMPT_CHARS = 1000

# text-frame prefixes: how a client tells a bad request from a full server from a bug on the server
BAD_REQUEST, OVERLOADED, SERVER_ERROR = "bad request: ", "overloaded: ", "server error: "


class RequestError(InputError):
    """A request the server refuses; the message names the key and what to send instead."""


@dataclass(frozen=True)
class GoalImage:
    """A picture of the desired end state, uint8 (H, W, 3); the start frame is the episode's first observation."""

    image: np.ndarray


@dataclass(frozen=True)
class Request:
    agent: np.ndarray
    wrist: np.ndarray | None  # None: not sent (a single-view policy needs none)
    state: np.ndarray  # float32 (state_dim,)
    kind: str  # text | visual | goal_image
    text: str | None = None
    first: np.ndarray | None = None
    last: np.ndarray | None = None
    goal: np.ndarray | None = None
    reset: bool = False
    seed: int | None = None
    ignored: tuple[str, ...] = ()  # keys the request carried that the server does not read (sorted)


def _ignored_hint(ignored: tuple[str, ...]) -> str:
    """A missing key's refusal names the keys that were ignored: one of them may be the missing one misspelt."""
    if not ignored:
        return ""
    names = ", ".join(short_repr(k) for k in ignored[:8])
    more = f" and {len(ignored) - 8} more" if len(ignored) > 8 else ""
    return f" (the request's other keys, {names}{more}, are not read)"


def _image(msg: dict[str, Any], key: str) -> np.ndarray:
    value = msg[key]
    if not isinstance(value, np.ndarray):
        raise RequestError(f"{key!r} must be a uint8 (H, W, 3) numpy array, got {type(value).__name__}")
    if value.dtype != np.uint8 or value.ndim != 3 or value.shape[-1] != 3 or 0 in value.shape:
        raise RequestError(f"{key!r} must be uint8 (H, W, 3) (height, width, RGB), got {value.dtype} "
                           f"{tuple(value.shape)}; convert CHW images with image.transpose(1, 2, 0)")
    return value


def _state(msg: dict[str, Any], state_dim: int) -> np.ndarray:
    value = msg[OBS_STATE]
    if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
        kind = value.dtype if isinstance(value, np.ndarray) else type(value).__name__
        raise RequestError(f"{OBS_STATE!r} must be a float32 numpy array of shape ({state_dim},), got {kind}")
    if value.shape != (state_dim,):
        raise RequestError(f"{OBS_STATE!r} must have shape ({state_dim},) (the policy's state_dim), "
                           f"got {tuple(value.shape)}")
    with np.errstate(over="ignore"):  # a float64 beyond float32's range becomes inf, refused below
        state = value.astype(np.float32, copy=False)
    bad = np.flatnonzero(~np.isfinite(state))
    if bad.size:
        raise RequestError(f"{OBS_STATE!r} has NaN or inf at index {bad[:8].tolist()} (values "
                           f"{value[bad[:8]].tolist()}, as float32); send finite values")
    return state


def _flag(msg: dict[str, Any], key: str) -> bool:
    value = msg.get(key, False)
    if not isinstance(value, bool | np.bool_):
        raise RequestError(f"{key!r} must be a bool, got {type(value).__name__} {short_repr(value)}")
    return bool(value)


def _seed(msg: dict[str, Any], reset: bool) -> int | None:
    if SEED not in msg:
        return None
    value = msg[SEED]
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= int(value) < 2**63:
        raise RequestError(f"{SEED!r} must be an int in [0, 2**63), got {type(value).__name__} {short_repr(value)}")
    if not reset:
        raise RequestError(f"{SEED!r} is read only when a request starts an episode: send it with {RESET!r}: true")
    return int(value)


def parse_request(msg: dict[str, Any], state_dim: int, wrist_view: bool = True,
                  ignored: Sequence[str] = ()) -> Request:
    """Check a decoded request and return it; a ``RequestError`` names the first bad key. ``wrist_view`` False (a
    single-view policy): the wrist image may be left out. Keys other than ``KEYS`` are not read: those of ``msg``
    and ``ignored`` (the ones ``wire.unpack_request`` skipped) are returned in ``Request.ignored``."""
    unread = tuple(sorted({*ignored, *(k for k in msg if k not in KEYS)}))
    needed = (OBS_IMAGE, OBS_WRIST, OBS_STATE) if wrist_view else (OBS_IMAGE, OBS_STATE)
    for key in needed:
        if key not in msg:
            raise RequestError(f"missing key {key!r}; a request needs {list(needed)} and a prompt"
                               + _ignored_hint(unread))
    wrist = _image(msg, OBS_WRIST) if OBS_WRIST in msg else None
    agent, state = _image(msg, OBS_IMAGE), _state(msg, state_dim)
    reset = _flag(msg, RESET)
    seed = _seed(msg, reset)
    given = [kind for kind, keys in PROMPT_KINDS.items() if any(k in msg for k in keys)]
    if len(given) != 1:
        what = "no prompt" if not given else f"several prompts ({', '.join(given)})"
        raise RequestError(f"{what}: send exactly one of {PROMPT!r} (text), {GOAL_FIRST!r} + {GOAL_LAST!r} "
                           f"(a demonstration's first and last frame) or {GOAL_IMAGE!r} (the goal state)"
                           + (_ignored_hint(unread) if not given else ""))
    kind = given[0]
    common = dict(agent=agent, wrist=wrist, state=state, kind=kind, reset=reset, seed=seed, ignored=unread)
    if kind == "text":
        text = msg[PROMPT]
        if not isinstance(text, str) or not text.strip():
            raise RequestError(f"{PROMPT!r} must be a non-empty string, got {type(text).__name__} "
                               f"{short_repr(text)}")
        if len(text) > MAX_PROMPT_CHARS:
            raise RequestError(f"{PROMPT!r} has {len(text)} characters; at most {MAX_PROMPT_CHARS} are accepted (the "
                               "text tower reads only the first 64-77 tokens): send the instruction alone")
        return Request(**common, text=text)
    if kind == "visual":
        missing = [k for k in (GOAL_FIRST, GOAL_LAST) if k not in msg]
        if missing:
            raise RequestError(f"missing key {missing[0]!r}: a visual prompt needs both {GOAL_FIRST!r} and "
                               f"{GOAL_LAST!r}" + _ignored_hint(unread))
        first, last = _image(msg, GOAL_FIRST), _image(msg, GOAL_LAST)
        if first.shape != last.shape:
            raise RequestError(f"{GOAL_FIRST!r} {tuple(first.shape)} and {GOAL_LAST!r} {tuple(last.shape)} "
                               "must have the same shape")
        return Request(**common, first=first, last=last)
    return Request(**common, goal=_image(msg, GOAL_IMAGE))


def build_request(observation: dict[str, np.ndarray], prompt: Any, reset: bool = False,
                  seed: int | None = None) -> dict[str, Any]:
    """A request map from an observation dict (agentview, wrist, state, as our envs give) and a prompt.

    ``prompt``: a str or ``TextPrompt`` (text), a ``VisualPrompt`` (first and last frame) or a ``GoalImage``.
    """
    for key in ("agentview", "state"):
        if key not in observation:
            raise InputError(f"observation lacks {key!r}; it has {sorted(observation)}")
    msg: dict[str, Any] = {OBS_IMAGE: np.asarray(observation["agentview"]),
                           OBS_STATE: np.asarray(observation["state"], dtype=np.float32)}
    if "wrist" in observation:  # a single-view robot sends none (the server says whether its policy needs one)
        msg[OBS_WRIST] = np.asarray(observation["wrist"])
    if isinstance(prompt, str):
        msg[PROMPT] = prompt
    elif isinstance(prompt, GoalImage):
        msg[GOAL_IMAGE] = np.asarray(prompt.image)
    elif hasattr(prompt, "text") and isinstance(prompt.text, str):  # TextPrompt (duck-typed: no torch import)
        msg[PROMPT] = prompt.text
    elif hasattr(prompt, "first_frame") and hasattr(prompt, "last_frame"):  # VisualPrompt
        msg[GOAL_FIRST], msg[GOAL_LAST] = np.asarray(prompt.first_frame), np.asarray(prompt.last_frame)
    else:
        raise InputError(f"prompt must be a str, TextPrompt, VisualPrompt or GoalImage, got {type(prompt).__name__}")
    if reset:
        msg[RESET] = True
        if seed is not None:
            msg[SEED] = int(seed)
    elif seed is not None:
        raise InputError("seed is read only when an episode starts: pass reset=True with it")
    return msg
