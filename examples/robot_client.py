"""A robot-side control loop against `robomutual serve`, with robomutual's own client.

    robomutual serve --policy=<train run>/checkpoints/last          # on the GPU / policy machine
    python examples/robot_client.py --server=ws://127.0.0.1:8000 --task=drawer-open --prompt="open the drawer"
    python examples/robot_client.py --server=... --task=drawer-open --goal_image=goal.png   # a picture of the end state

The "robot" here is the built-in Meta-World task (so the example runs anywhere the `sim` extra is installed); on a
real robot, replace `RobotStandIn` with your drivers and keep the contract its docstring states. The loop is what
`robomutual eval --server=... --execution=receding --early_stop` does: reset the policy at every episode start, send
an observation, execute the returned chunk (receding horizon: every action of a chunk, then ask again), stop at
success or the step budget.
"""

from __future__ import annotations

import argparse

import numpy as np

from robomutual.serving import PolicyClient
from robomutual.serving.protocol import GoalImage
from robomutual.serving.remote import RemotePolicy


class RobotStandIn:
    """What the server expects of a robot, with a simulated one behind it.

    - ``agentview`` and ``wrist``: uint8 RGB images, height x width x 3, in the orientation the training data had
      (the built-in demos are upright; LIBERO's HDF5 files store robosuite's upside-down renders, and a policy
      trained on them must be sent upside-down images). Any size: the server resizes to the policy's input. A goal
      image (`--goal_image`) must have the size of the episode's first agent view, its start frame.
    - ``state``: float32, the layout of the training data's robot states (built-in suites: hand xyz + gripper
      opening, 4 values; LIBERO: its 9-d layout). The checkpoint's metadata names the expected shape.
    - actions: the training data's action space and control rate (built-in: delta xyz + gripper in [-1, 1]).
    """

    def __init__(self, task: str, max_steps: int) -> None:
        from robomutual.envs.metaworld_env import MetaWorldTaskEnv
        from robomutual.envs.tasks import get_task

        self.env = MetaWorldTaskEnv(get_task("ambiguous", task), max_steps=max_steps)

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        observation, _ = self.env.reset(seed=seed)
        return observation

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool, bool]:
        observation, _, terminated, truncated, info = self.env.step(action)
        return observation, bool(info["is_success"]), terminated or truncated

    def close(self) -> None:
        self.env.close()


def load_goal_image(path: str, size: tuple[int, int]) -> np.ndarray:
    """A PNG/JPEG as uint8 RGB (H, W, 3) at ``size``, the size of the robot's agent view (what the server pairs it
    with as the episode's start frame)."""
    from PIL import Image

    image = Image.open(path).convert("RGB")
    if image.size != (size[1], size[0]):
        image = image.resize((size[1], size[0]), Image.Resampling.BILINEAR)
    return np.asarray(image, dtype=np.uint8)


def run_episode(policy: RemotePolicy, robot: RobotStandIn, prompt: object, seed: int, max_steps: int) -> bool:
    observation = robot.reset(seed)
    policy.reset()  # a new episode on the server: re-seeded noise, and a goal image's start frame is this one
    for _ in range(max_steps):
        action = policy.select_action(observation, prompt)
        observation, success, done = robot.step(action)
        if success:
            return True
        if done:
            return False
    return False


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="ws://127.0.0.1:8000")
    p.add_argument("--token", default=None, help="the server's token, if it has one")
    p.add_argument("--task", default="drawer-open", help="a task of the built-in `ambiguous` suite (the stand-in robot)")
    p.add_argument("--prompt", default=None, help="a text prompt")
    p.add_argument("--goal_image", default=None, help="a PNG of the desired end state (instead of --prompt)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--max_steps", type=int, default=120)
    args = p.parse_args()
    if (args.prompt is None) == (args.goal_image is None):
        p.error("give exactly one of --prompt and --goal_image")
    robot = RobotStandIn(args.task, args.max_steps)
    prompt: object = args.prompt
    if args.goal_image is not None:
        prompt = GoalImage(load_goal_image(args.goal_image, robot.reset(seed=0)["agentview"].shape[:2]))
    with PolicyClient(args.server, token=args.token) as client:  # connects (and reads the server's metadata)
        spec = client.metadata["observation"]
        print(f"serving {client.metadata['policy']['checkpoint']}; it expects {spec}")
        policy = RemotePolicy(client, execution="receding")
        wins = [run_episode(policy, robot, prompt, seed=1000 + ep, max_steps=args.max_steps)
                for ep in range(args.episodes)]
    robot.close()
    print(f"success {sum(wins)} / {len(wins)}")


if __name__ == "__main__":
    main()
