"""Which keys of a dataset hold the two camera views, the robot state, the action and the instruction.

Every verb that reads episodes takes ``--keys.*`` (pretrain, embed, train, eval's prompt dataset), and a trained
policy records the keys it was trained with, so evaluation reads its prompt demos the way training read its demos.
A key left unset takes the format's default:

| key | LeRobotDataset v3 (a feature name) | HDF5, LIBERO / ours (a path under data/demo_i) |
|---|---|---|
| agent | the one non-wrist camera | obs/agentview_rgb |
| wrist | the one camera named *wrist* or *hand*, if any | obs/eye_in_hand_rgb, if present |
| state | observation.state | robot_states |
| action | action | actions |
| instruction | the episode's task string (meta/tasks.parquet) | problem_info's language_instruction |

``wrist="none"`` reads one camera only (a single-view dataset, or a second camera to leave out), and ``rotate180``
turns every image by 180 degrees as it is read: LIBERO's LeRobot conversions store upright images, while LIBERO's
simulator (and its own HDF5 files) render them upside down, so a policy trained on a conversion and evaluated in
the simulator must see them turned. openpi-style LeRobot keys, for example:
``--keys.agent=image --keys.wrist=wrist_image --keys.state=state --keys.action=actions``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

from robomutual.errors import InputError

NO_CAMERA = "none"


@dataclass(frozen=True)
class DataKeys:
    # The agent-view camera: a LeRobot feature (observation.images.image) or an HDF5 path under data/demo_i
    # (obs/agentview_rgb); unset: the format's default.
    agent: str | None = None
    # The wrist camera, as `agent`; "none" for a single-view dataset; unset: the wrist camera if the data has one.
    wrist: str | None = None
    # The robot state: a LeRobot feature (observation.state) or an HDF5 dataset (robot_states).
    state: str | None = None
    # The action: a LeRobot feature (action) or an HDF5 dataset (actions).
    action: str | None = None
    # Where the instruction comes from: unset, the episode's task (LeRobot) / problem_info (HDF5); else a LeRobot
    # column of the data files holding a string per frame, or an HDF5 attribute of each demo group.
    instruction: str | None = None
    # Turn every image by 180 degrees when it is read (LIBERO's LeRobot conversions, for LIBERO's simulator);
    # unset: false (for evaluation's prompt demos: as the policy was trained).
    rotate180: bool | None = None

    def __post_init__(self) -> None:
        for name in ("agent", "wrist", "state", "action", "instruction"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, str) or not value.strip()):
                raise InputError(f"keys.{name}={value!r} must be a non-empty key name (or left unset)")
        if isinstance(self.wrist, str) and self.wrist.lower() == NO_CAMERA:  # --keys.wrist=None as well
            object.__setattr__(self, "wrist", NO_CAMERA)

        if isinstance(self.agent, str) and self.agent.lower() == NO_CAMERA:
            raise InputError("keys.agent='none': the agent view is required (only the wrist camera may be left out)")

    @property
    def single_view(self) -> bool:
        return self.wrist == NO_CAMERA

    def to_dict(self) -> dict[str, object]:
        """The keys that are set (unset ones take the format's default)."""
        return {k: v for k, v in asdict(self).items() if v is not None}

    def reads_like(self, other: DataKeys) -> bool:
        """Whether the two read a dataset the same way (an explicit rotate180=false is the default)."""
        def norm(keys: DataKeys) -> dict[str, object]:
            return {k: v for k, v in keys.to_dict().items() if not (k == "rotate180" and v is False)}
        return norm(self) == norm(other)

    def over(self, base: DataKeys) -> DataKeys:
        """These keys where set, ``base``'s elsewhere (evaluation's flags over the keys a policy was trained with)."""
        return DataKeys(**{**base.to_dict(), **self.to_dict()})

    @classmethod
    def from_dict(cls, data: dict[str, object] | None) -> DataKeys:
        data = dict(data or {})
        unknown = sorted(set(data) - set(cls.__dataclass_fields__))
        if unknown:
            raise InputError(f"unknown dataset keys {unknown}; known: {sorted(cls.__dataclass_fields__)}")
        return cls(**data)

    def describe(self) -> str:
        """The keys as the flags that set them (for error messages)."""
        set_keys = self.to_dict()
        return " ".join(f"--keys.{k}={v}" for k, v in set_keys.items()) or "(default keys)"


DEFAULT_KEYS = DataKeys()
