"""A robot-side loop with openpi's own client (`openpi-client`), against `robomutual serve` or any openpi server.

    python -m venv openpi-env && openpi-env/bin/pip install openpi-client==0.1.2 "numpy<2" typing_extensions
    robomutual serve --policy=<train run>/checkpoints/last
    openpi-env/bin/python examples/openpi_robot_client.py --host=ws://127.0.0.1:8000 --replay=episode.npz \
        --prompt="open the drawer"

openpi-client pins numpy < 2, so it lives in its own environment; this script needs nothing else. The robot is a
class with `reset()`, `observe()` and `act(action)`: `ReplayRobot` sends the observations of a recorded episode
(an .npz with `agentview` (T, H, W, 3) uint8, `wrist` (T, H, W, 3) uint8 and `state` (T, S) float32) and only
prints the actions, which checks the wiring (keys, shapes, orientation, token) before a real robot moves. For a
real robot, write the same three methods over your drivers, with the contract of examples/robot_client.py:
images uint8 RGB in the training data's orientation, the state in the training data's layout, actions in its
action space.

The chunk is executed open loop (receding horizon): every action of a chunk, then the next request. A request
with `reset: True` starts an episode on the server (its noise re-seeded; a `goal/image` prompt's start frame is
that request's observation).
"""

from __future__ import annotations

import argparse

import numpy as np
from openpi_client.websocket_client_policy import WebsocketClientPolicy


class ReplayRobot:
    """A recorded episode played back: observe() returns frame t, act() advances t and prints the action."""

    def __init__(self, path: str) -> None:
        data = np.load(path)
        self.agentview, self.wrist = data["agentview"], data["wrist"]
        self.state = data["state"].astype(np.float32)
        if not (self.agentview.dtype == self.wrist.dtype == np.uint8 and self.agentview.ndim == 4):
            raise SystemExit(f"{path}: agentview / wrist must be uint8 (T, H, W, 3) arrays")
        self.t = 0

    def __len__(self) -> int:
        return len(self.state)

    def reset(self) -> None:
        self.t = 0

    def observe(self) -> dict[str, np.ndarray]:
        return {"observation/image": self.agentview[self.t], "observation/wrist_image": self.wrist[self.t],
                "observation/state": self.state[self.t]}

    def act(self, action: np.ndarray) -> bool:
        """Apply one action; True while the episode goes on."""
        print(f"step {self.t:3d}: action {np.array2string(action, precision=3, suppress_small=True)}")
        self.t += 1
        return self.t < len(self)


def run_episode(policy: WebsocketClientPolicy, robot: ReplayRobot, prompt: str, seed: int) -> int:
    """Steps executed. The first request of the episode carries reset (and the seed of the server's noise)."""
    robot.reset()
    steps, first, running = 0, True, True
    while running:
        request = {**robot.observe(), "prompt": prompt}
        if first:
            request.update({"reset": True, "seed": seed})
            first = False
        chunk = policy.infer(request)["actions"]  # (chunk, action_dim) float32
        for action in chunk:
            steps += 1
            running = robot.act(action)
            if not running:
                break
    return steps


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--host", default="ws://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="the server's token (sent as `Authorization: Api-Key <token>`)")
    p.add_argument("--replay", required=True, help="an .npz with agentview, wrist and state arrays")
    p.add_argument("--prompt", required=True)
    p.add_argument("--episodes", type=int, default=1)
    args = p.parse_args()
    policy = WebsocketClientPolicy(host=args.host, api_key=args.token)
    meta = policy.get_server_metadata()
    print(f"server: {meta.get('policy', {}).get('checkpoint')}; observation {meta.get('observation')}; "
          f"action {meta.get('action')}")
    robot = ReplayRobot(args.replay)
    for episode in range(args.episodes):
        print(f"episode {episode}: {run_episode(policy, robot, args.prompt, seed=episode)} steps")


if __name__ == "__main__":
    main()
