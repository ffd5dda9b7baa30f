"""A gymnasium environment per Meta-World task, with two camera views and a language instruction.

Observation (what a policy sees): ``agentview`` (corner4 camera, rotated upright) and ``wrist``
(gripperPOV) uint8 images of ``image_size`` pixels, and ``state`` = hand position (3) + gripper opening (1).
The goal coordinates are never part of it; the full 39-d Meta-World vector that the scripted experts need
is in ``info["expert_obs"]``. ``info["is_success"]`` is Meta-World's success flag at that step.
``success_probe(other_task)`` reads another task's success flag on this environment's state (the guard of
the `wrong` control: see ``SuccessProbe``).
"""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import metaworld
import mujoco
import numpy as np
from gymnasium import spaces
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

from robomutual.envs.rendering import FastRenderer, check_image_size, hide_sites
from robomutual.envs.tasks import TaskSpec, get_task
from robomutual.errors import InputError

AGENT_CAMERA = "corner4"
WRIST_CAMERA = "gripperPOV"
UPSIDE_DOWN_CAMERAS = ("corner", "corner2", "corner3", "corner4", "topview")  # Meta-World renders these flipped
_ = metaworld  # imported for its side effect of registering assets


def upright(image: np.ndarray, camera: str) -> np.ndarray:
    return np.ascontiguousarray(image[::-1, ::-1]) if camera in UPSIDE_DOWN_CAMERAS else image


class MetaWorldTaskEnv(gym.Env):
    """One task of a built-in suite (see ``robomutual.envs.tasks``)."""

    metadata: ClassVar[dict] = {"render_modes": ["rgb_array"], "render_fps": 80}

    def __init__(self, task: TaskSpec | str, suite: str = "ambiguous", image_size: int = 96,
                 agent_camera: str = AGENT_CAMERA, wrist_camera: str | None = WRIST_CAMERA,
                 max_steps: int | None = None, render_images: bool = True) -> None:
        self.spec_task = task if isinstance(task, TaskSpec) else get_task(suite, task)
        max_steps = self.spec_task.max_steps if max_steps is None else max_steps
        self.image_size = check_image_size(image_size)
        if not 1 <= max_steps <= 500:
            raise ValueError(f"max_steps={max_steps} must be in [1, 500] (Meta-World's episode limit is 500)")
        self.max_steps = max_steps
        self._env = ALL_V3_ENVIRONMENTS[self.spec_task.env_name]()
        # Randomised resets through Meta-World's own seeded sampler, so that its rejection loops (which
        # redraw until, say, the puck is far enough from the goal) keep working.
        self._env._partially_observable = False  # experts read the goal from obs[36:39]
        self._env.__dict__.pop("sawyer_observation_space", None)  # cached with the goal zeroed: recompute
        self._env._set_task_called = True
        self._env._freeze_rand_vec = False
        self._env.seeded_rand_vec = True
        space = self._env._random_reset_space
        if self.spec_task.reset_low is not None:
            low = np.array(self.spec_task.reset_low, dtype=np.float64)
            high = np.array(self.spec_task.reset_high, dtype=np.float64)
            if low.shape != space.low.shape or high.shape != space.low.shape:
                raise ValueError(f"{self.spec_task.key}: the reset range has {low.size} values, "
                                 f"Meta-World's {self.spec_task.env_name} needs {space.low.size}")
            self._env._random_reset_space = spaces.Box(low, high, dtype=np.float64)
        cams = [self._env.model.camera(i).name for i in range(self._env.model.ncam)]
        for cam in (agent_camera, wrist_camera):
            if cam is not None and cam not in cams:
                raise ValueError(f"camera {cam!r} does not exist; Meta-World cameras are {cams}")
        self.agent_camera, self.wrist_camera = agent_camera, wrist_camera
        hide_sites(self._env.model, self.spec_task.visible_sites)
        self.render_images = render_images
        self._renderer = FastRenderer(self._env.model, image_size) if render_images else None
        self.task_description = self.spec_task.instruction
        img = spaces.Box(0, 255, (image_size, image_size, 3), dtype=np.uint8)
        obs_spaces: dict[str, spaces.Space] = {"state": spaces.Box(-np.inf, np.inf, (4,), dtype=np.float32)}
        if render_images:
            obs_spaces["agentview"] = img
            if wrist_camera is not None:
                obs_spaces["wrist"] = img
        self.observation_space = spaces.Dict(obs_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (4,), dtype=np.float32)
        self._steps = 0
        self._seeded = False
        self._expert_obs: np.ndarray | None = None

    # --- gymnasium API -------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        env = self._env
        if seed is not None or not self._seeded:
            # Meta-World draws the reset vector from its own generator: derive its seed from ours.
            env.seed(int(self.np_random.integers(2**31 - 1)))
            self._seeded = True
        if self.spec_task.hand_init_pos is not None:
            env.hand_init_pos = np.array(self.spec_task.hand_init_pos, dtype=np.float64)
        env.reset()
        # Some Meta-World resets move bodies without recomputing positions (faucet-open), so the first
        # observation would show last episode's object: always recompute after the (optional) joint override.
        obs = self._refresh(self.spec_task.qpos)
        self._steps = 0
        self._expert_obs = obs
        return self._observe(), {"is_success": False, "expert_obs": obs.copy(), "task": self.spec_task.name}

    def step(self, action: np.ndarray):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,) = (dx, dy, dz, gripper), got {action.shape}")
        obs, reward, terminated, truncated, info = self._env.step(np.clip(action, -1.0, 1.0))
        self._steps += 1
        self._expert_obs = obs
        info = dict(info)
        info["is_success"] = bool(info.get("success", 0.0))
        info["expert_obs"] = obs.copy()
        truncated = bool(truncated) or self._steps >= self.max_steps
        return self._observe(), float(reward), bool(terminated), truncated, info

    def render(self) -> np.ndarray:
        return self.render_camera(self.agent_camera)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()

    def success_probe(self, task: TaskSpec | str) -> SuccessProbe:
        """A probe of ``task``'s success criterion on this environment's state (``task`` names one of its suite)."""
        spec = task if isinstance(task, TaskSpec) else get_task(self.spec_task.suite, task)
        return SuccessProbe(self, spec)

    # --- helpers -------------------------------------------------------------------------------------
    def render_camera(self, camera: str) -> np.ndarray:
        if self._renderer is None:
            self._renderer = FastRenderer(self._env.model, self.image_size)
        return upright(self._renderer.render(self._env.data, camera), camera)

    @property
    def expert_obs(self) -> np.ndarray:
        if self._expert_obs is None:
            raise RuntimeError("call reset() before reading expert_obs")
        return self._expert_obs

    @property
    def physics_state(self) -> np.ndarray:
        """Full MuJoCo state (qpos, qvel) for the episode file's ``states``."""
        return np.concatenate([self._env.data.qpos.ravel(), self._env.data.qvel.ravel()]).astype(np.float64)

    def _refresh(self, qpos_override: dict[int, float]) -> np.ndarray:
        """Apply joint overrides, recompute kinematics, and return a consistent 39-d observation."""
        env = self._env
        if qpos_override:
            qpos, qvel = env.data.qpos.copy(), env.data.qvel.copy()
            for index, value in qpos_override.items():
                qpos[index] = value
                qvel[min(index, qvel.size - 1)] = 0.0
            env.set_state(qpos, qvel)  # set_state runs mj_forward
        else:
            mujoco.mj_forward(env.model, env.data)
        obs = env._get_obs()
        env._prev_obs = obs[:18].copy()
        obs[18:36] = obs[:18]  # Meta-World's frame-stack half starts as a copy of the current frame
        return obs.astype(np.float64)

    def _observe(self) -> dict[str, np.ndarray]:
        obs = self.expert_obs
        out = {"state": obs[:4].astype(np.float32)}
        if self.render_images:
            out["agentview"] = self.render_camera(self.agent_camera)
            if self.wrist_camera is not None:
                out["wrist"] = self.render_camera(self.wrist_camera)
        return out


class SuccessProbe:
    """Meta-World's own success flag of ANOTHER task of the same scene, evaluated on an environment's state.

    The `wrong` control runs task A prompted with its sibling B's prompt. Where B's success implies A's
    (pick-place carries the puck through the goal, which is reach's success), a policy that follows the
    wrong prompt would score on A; the probe says whether it did B. It is a render-less environment of B,
    reset with the episode's seed (so its objects and goal are drawn as A's are), whose physics state is
    overwritten with A's after each step before B's ``evaluate_state`` reads it: the criterion is
    Meta-World's, not a copy of it.
    """

    def __init__(self, env: MetaWorldTaskEnv, task: TaskSpec) -> None:
        if task.name == env.spec_task.name:
            raise InputError(f"a success probe of {task.name!r} on its own environment measures nothing; "
                             "probe another task of the family")
        self._env = env
        self.task = task
        self.shadow = MetaWorldTaskEnv(task, render_images=False, max_steps=env.max_steps)
        src, dst = env._env.model, self.shadow._env.model
        if (src.nq, src.nv, src.nmocap) != (dst.nq, dst.nv, dst.nmocap):
            self.shadow.close()
            raise InputError(f"{task.name!r} and {env.spec_task.name!r} do not share a scene (qpos sizes "
                             f"{dst.nq} and {src.nq}): the probe can only copy a state between tasks of one family")

    def reset(self, seed: int) -> None:
        """Reset the shadow with the seed the environment was just reset with; refuses a different start."""
        self.shadow.reset(seed=seed)
        if not np.array_equal(self.shadow.physics_state, self._env.physics_state):
            raise InputError(f"{self.task.name!r} reset with seed {seed} does not start where "
                             f"{self._env.spec_task.name!r} does: reset the environment with the same seed first "
                             "(and use tasks of one family, which share their initial-state distribution)")

    def success(self, action: np.ndarray) -> bool:
        """B's success flag on the environment's current state, computed as Meta-World's ``step`` computes it."""
        src, dst = self._env._env.data, self.shadow._env.data
        dst.qpos[:], dst.qvel[:] = src.qpos, src.qvel
        dst.mocap_pos[:], dst.mocap_quat[:] = src.mocap_pos, src.mocap_quat
        env = self.shadow._env
        mujoco.mj_forward(env.model, env.data)
        # as SawyerXYZEnv.step: observation (which also advances B's frame stack), clipped, then evaluate_state
        space = env.sawyer_observation_space
        obs = np.clip(env._get_obs(), a_min=space.low, a_max=space.high, dtype=np.float64)
        _, info = env.evaluate_state(obs, np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0))
        return bool(info["success"])

    def close(self) -> None:
        self.shadow.close()
