"""``PolicyClient``: ask a ``robomutual serve`` (or any openpi-protocol) server for action chunks.

    from robomutual.serving import PolicyClient
    client = PolicyClient("ws://127.0.0.1:8000", token=None)
    client.reset(seed=0)                                   # the next request starts an episode
    reply = client.infer(obs, "open the drawer")           # obs: agentview, wrist (uint8 HWC), state
    reply["actions"]                                       # float32 (chunk, action_dim)

Connecting waits for the server's metadata (``connect_timeout`` per try) and retries with exponential backoff for
up to ``retry_for`` seconds, so a client started before its server, or a server restarted under a running
client, is served as soon as it is back. A request that finds the connection gone reconnects the same way and is
sent again as the start of an episode (the new server process has no record of the old one): with the episode's
seed, and a ``GoalImage`` prompt becomes the explicit pair (episode start frame, goal). Each reconnect is logged
and counted in ``reconnects``; a server that comes back with another checkpoint or action spec raises
``ServerChanged`` instead. A request that gets no reply in ``request_timeout`` raises ``TimeoutError`` and
drops the connection (a late reply must not be taken for the next request's). A request larger than the
server's ``--max_message_mb`` (the server closes with 1009) raises ``RequestRejected`` and is not resent; a
server whose policy failed to load (it closes with 1011) raises ``ServerFailed`` and is not retried.
"""

from __future__ import annotations

import logging
import time
from typing import Any

import numpy as np
from websockets.exceptions import ConnectionClosed, InvalidStatus, InvalidURI, WebSocketException
from websockets.frames import CloseCode
from websockets.sync.client import ClientConnection, connect

from robomutual.errors import InputError, RobomutualError
from robomutual.serving.protocol import (
    BAD_REQUEST,
    GOAL_FIRST,
    GOAL_IMAGE,
    GOAL_LAST,
    OVERLOADED,
    build_request,
)
from robomutual.serving.wire import packb, unpackb

log = logging.getLogger(__name__)


class ServingError(RobomutualError, RuntimeError):
    """The server answered with an error."""


class RequestRejected(ServingError):
    """The server refused the request (the message names the key)."""


class ServerOverloaded(ServingError):
    """The server's queue was full; retrying after a short wait may succeed."""


class ServerFailed(ServingError):
    """Inference failed on the server (the message carries its traceback)."""


class Unauthorized(ServingError):
    """The server refused the token (or its absence)."""


class ServerChanged(ServingError):
    """After a reconnect the server serves another checkpoint or action spec than before."""


def _identity(metadata: dict[str, Any]) -> dict[str, Any]:
    """What must not change under a running client: the checkpoint and the shape of its actions."""
    policy = metadata.get("policy")
    return {"checkpoint_id": policy.get("checkpoint_id") if isinstance(policy, dict) else None,
            "action": metadata.get("action")}


class PolicyClient:
    def __init__(self, url: str, token: str | None = None, connect_timeout: float = 10.0,
                 request_timeout: float = 30.0, retry_for: float = 30.0, backoff: tuple[float, float] = (0.1, 2.0),
                 max_message_mb: float = 64.0) -> None:
        if not url.startswith(("ws://", "wss://")):
            raise InputError(f"server url {url!r} must start with ws:// or wss:// (for example ws://127.0.0.1:8000)")
        self.url, self.token = url, token
        self.connect_timeout, self.request_timeout, self.retry_for = connect_timeout, request_timeout, retry_for
        self.backoff, self.max_size = backoff, int(max_message_mb * 2**20)
        self.reconnects = 0
        self._ws: ClientConnection | None = None
        self.metadata: dict[str, Any] = {}
        self._identity: dict[str, Any] | None = None  # the first connection's checkpoint id and action spec
        self._starts_episode, self._seed = True, None
        self._episode_frame: np.ndarray | None = None
        self.connect()

    # --- connection ----------------------------------------------------------------------------------
    def _try_connect(self) -> None:
        headers = {"Authorization": f"Api-Key {self.token}"} if self.token else None
        # legacy=True: a connection that outlives this call (websockets 17.1+ deprecates it without the flag)
        ws = connect(self.url, compression=None, max_size=self.max_size, additional_headers=headers,
                     open_timeout=self.connect_timeout, legacy=True)
        try:
            # a server that is still loading holds the metadata until it is ready
            frame = ws.recv(timeout=self.connect_timeout)
        except ConnectionClosed as exc:
            ws.close()
            if exc.rcvd is not None and exc.rcvd.code == CloseCode.INTERNAL_ERROR:  # retrying will not load it
                raise ServerFailed(f"{self.url} closed the connection before sending its metadata: "
                                   f"{exc.rcvd.reason or 'internal error'}") from None
            raise
        except BaseException:
            ws.close()
            raise
        if isinstance(frame, str):
            ws.close()
            raise ServingError(f"{self.url} sent text instead of its metadata: {frame[:200]}")
        metadata = unpackb(frame)
        identity = _identity(metadata)
        if self._identity is not None and identity != self._identity:
            ws.close()
            raise ServerChanged(f"{self.url} came back serving another policy: it served {self._identity} and now "
                                f"serves {identity}; make a new PolicyClient (and restart the episode) to use it")
        self._ws, self.metadata = ws, metadata
        self._identity = identity

    def connect(self) -> None:
        """(Re)connect, retrying with exponential backoff for up to ``retry_for`` seconds."""
        self.close()
        deadline, delay = time.monotonic() + self.retry_for, self.backoff[0]
        while True:
            try:
                self._try_connect()
                return
            except InvalidStatus as exc:
                if exc.response.status_code == 401:  # retrying will not make a wrong token right
                    raise Unauthorized(f"{self.url} refused the token: "
                                       f"{exc.response.body.decode(errors='replace').strip()}") from None
                error: Exception = exc
            except InvalidURI as exc:
                raise InputError(f"server url {self.url!r} is not a WebSocket URI: {exc}") from None
            except (OSError, TimeoutError, WebSocketException) as exc:  # refused, reset, handshake or metadata timeout
                error = exc
            if time.monotonic() + delay > deadline:
                raise ConnectionError(f"no policy server at {self.url} after {self.retry_for:.0f} s "
                                      f"(last error: {type(error).__name__}: {error}); start one with "
                                      "`robomutual serve --policy=...`") from error
            time.sleep(delay)
            delay = min(2 * delay, self.backoff[1])

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- requests ------------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> None:
        """The next request starts an episode: the server re-seeds its noise (``seed``, default the server's
        --seed) and takes that observation as the start frame of ``GoalImage`` prompts."""
        self._starts_episode, self._seed = True, seed

    def infer(self, observation: dict[str, np.ndarray], prompt: Any) -> dict[str, Any]:
        """The server's reply (``actions`` float32 (chunk, action_dim), ``server_timing``, ``prompt_cached``).

        ``prompt``: a str / ``TextPrompt``, a ``VisualPrompt`` (a demonstration's first and last frame) or a
        ``GoalImage`` (the desired end state, started from the episode's first observation).
        """
        if self._starts_episode:
            # a copy: the caller may reuse (overwrite) its observation buffers between steps
            self._episode_frame = np.array(observation["agentview"], copy=True)
        fresh = self._ws is None  # dropped after a timeout: the next connection is a new server session
        if fresh:
            self.connect()
        try:
            reply = self._round_trip(self._message(observation, prompt, restart=fresh))
        except TimeoutError:  # an OSError too, but a slow server is not a lost one: the caller decides
            raise
        except (ConnectionClosed, OSError) as exc:
            log.warning("connection to %s lost (%s: %s); reconnecting and restarting the episode on the server",
                        self.url, type(exc).__name__, exc)
            self.connect()
            self.reconnects += 1
            reply = self._round_trip(self._message(observation, prompt, restart=True))
        self._starts_episode = False
        return reply

    def _message(self, observation: dict[str, np.ndarray], prompt: Any, restart: bool) -> dict[str, Any]:
        """The request; ``restart``: the server session is new, so this request must start the episode again."""
        starts = self._starts_episode or restart
        msg = build_request(observation, prompt, reset=starts, seed=self._seed if starts else None)
        if restart and not self._starts_episode and GOAL_IMAGE in msg:
            # the new session would take this observation as the start frame: send the episode's own instead
            msg[GOAL_FIRST], msg[GOAL_LAST] = self._episode_frame, msg.pop(GOAL_IMAGE)
        return msg

    def _round_trip(self, msg: dict[str, Any]) -> dict[str, Any]:
        assert self._ws is not None, "connect() first"
        data = packb(msg)
        try:
            self._ws.send(data)
            frame = self._ws.recv(timeout=self.request_timeout)
        except TimeoutError:
            self.close()  # the late reply would otherwise answer the next request
            raise TimeoutError(f"{self.url} gave no reply within {self.request_timeout} s "
                               "(pass a larger request_timeout= for a slow policy)") from None
        except ConnectionClosed as exc:
            if exc.rcvd is None or exc.rcvd.code != CloseCode.MESSAGE_TOO_BIG:
                raise
            self.close()  # resending would be refused the same way
            server = self.metadata.get("server")
            limit = server.get("max_message_bytes") if isinstance(server, dict) else None
            said = f"its max_message_bytes is {limit}" if limit else f"it said: {exc.rcvd.reason}"
            raise RequestRejected(f"the request is {len(data)} bytes, more than {self.url} takes ({said}): send "
                                  "smaller images, or start the server with a larger --max_message_mb") from None
        if isinstance(frame, str):
            if frame.startswith(BAD_REQUEST):
                raise RequestRejected(frame[len(BAD_REQUEST):])
            if frame.startswith(OVERLOADED):
                raise ServerOverloaded(frame[len(OVERLOADED):])
            raise ServerFailed(frame)
        reply = unpackb(frame)
        if "actions" not in reply:
            raise ServerFailed(f"{self.url} replied without 'actions' (keys {sorted(reply)})")
        reply["actions"] = np.array(reply["actions"], dtype=np.float32)  # writable, owned by the caller
        return reply
