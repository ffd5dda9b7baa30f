"""LeRobotDataset v3 folders (codebase_version v3.x), read without depending on ``lerobot`` itself.

    demos = read_lerobot("path/to/dataset")      # the folder that holds meta/info.json

Layout: meta/info.json (fps, features, data_path, video_path), meta/tasks.parquet (task_index and the task
string, as a column or as the pandas index), meta/episodes/chunk-*/file-*.parquet (one row per episode:
episode_index, length, data/chunk_index, data/file_index, videos/<key>/{chunk_index, file_index,
from_timestamp}), data/chunk-*/file-*.parquet (one row per frame: episode_index, frame_index, task_index,
action, observation.state, next.done if recorded), videos/<key>/chunk-*/file-*.mp4 (several episodes per file,
decoded with PyAV). Camera features of dtype ``image`` (PNG bytes in the data parquet) are read too.

Which camera is the agent view and which the wrist: ``agent_key`` / ``wrist_key``, or, when not given, the one
camera whose name contains "wrist" or "hand" is the wrist and the one other camera the agent view; a dataset
with more cameras must name them. Episodes decode lazily, and the last few decoded episodes are kept.
"""

from __future__ import annotations

import io
import json
from collections import OrderedDict
from pathlib import Path

import numpy as np

from robomutual.data.demo import Demo
from robomutual.data.keys import NO_CAMERA
from robomutual.errors import InputError

SUPPORTED_MAJOR = "v3"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
WRIST_WORDS = ("wrist", "hand")


def is_lerobot_root(path: str | Path) -> bool:
    return (Path(path) / "meta" / "info.json").is_file()


def _read_parquet(path: Path):
    import pyarrow.parquet as pq

    if not path.is_file():
        raise InputError(f"{path} does not exist (named by the dataset's metadata)")
    try:
        return pq.read_table(path)
    except Exception as exc:  # pyarrow raises several types for damaged files
        raise InputError(f"{path} is not a readable parquet file ({exc})") from exc


def _pick_cameras(features: dict, agent_key: str | None, wrist_key: str | None, info_path: Path) -> dict[str, str]:
    """camera role -> feature: the keys given, else the one wrist-named camera and the one other camera."""
    cameras = [k for k, v in features.items() if isinstance(v, dict) and v.get("dtype") in ("video", "image")]
    for flag, key in (("agent", agent_key), ("wrist", wrist_key)):
        if key is not None and key != NO_CAMERA and key not in cameras:
            raise InputError(f"{info_path}: --keys.{flag}={key} is not among the dataset's camera features {cameras}")
    single = wrist_key == NO_CAMERA
    if wrist_key is None:
        wrists = [k for k in cameras if any(w in k.lower() for w in WRIST_WORDS) and k != agent_key]
        if len(wrists) > 1:
            raise InputError(f"{info_path}: several wrist-like cameras {wrists}; name one with --keys.wrist=<feature> "
                             "(or --keys.wrist=none for a single view)")
        wrist_key = wrists[0] if wrists else None
    elif single:
        wrist_key = None
    if agent_key is None:
        others = [k for k in cameras if k != wrist_key]
        if single and len(others) > 1:  # one view asked for: the non-wrist camera, if only one is
            others = [k for k in others if not any(w in k.lower() for w in WRIST_WORDS)] or others
        if len(others) != 1:
            raise InputError(f"{info_path}: cannot tell the agent-view camera among {others or cameras}; name it with "
                             f"--keys.agent=<feature> (cameras: {cameras})")
        agent_key = others[0]
    return {"agent": agent_key, **({"wrist": wrist_key} if wrist_key else {})}


class LeRobotV3:
    def __init__(self, root: str | Path, agent_key: str | None = None, wrist_key: str | None = None,
                 state_key: str | None = None, action_key: str | None = None, instruction_key: str | None = None,
                 cache_episodes: int = 4) -> None:
        state_key, action_key = state_key or "observation.state", action_key or "action"
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise InputError(f"{self.root} is not a LeRobotDataset folder: meta/info.json is missing")
        try:
            self.info = json.loads(info_path.read_text())
        except json.JSONDecodeError as exc:
            raise InputError(f"{info_path} is not JSON ({exc})") from exc
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith(SUPPORTED_MAJOR + "."):
            raise InputError(f"{info_path}: codebase_version {version or '(missing)'!r} is not supported; this reader "
                             "reads v3.x (convert v2.1 datasets with lerobot's convert_dataset_v21_to_v30)")
        features = self.info.get("features")
        if not isinstance(features, dict):
            raise InputError(f"{info_path}: key 'features' is missing")
        for flag, key in (("state", state_key), ("action", action_key)):
            if key not in features:
                raise InputError(f"{info_path}: feature {key!r} is missing; name the dataset's {flag} feature with "
                                 f"--keys.{flag}=<feature> (features: {sorted(features)})")
        if instruction_key is not None and instruction_key not in features:
            raise InputError(f"{info_path}: --keys.instruction={instruction_key} is not a feature of the dataset "
                             f"(features: {sorted(features)}); leave it unset to use each episode's task")
        self.instruction_key = instruction_key
        if "fps" not in self.info:
            raise InputError(f"{info_path}: key 'fps' is missing")
        self.fps = float(self.info["fps"])
        self.features, self.state_key, self.action_key = features, state_key, action_key
        self.cameras = _pick_cameras(features, agent_key, wrist_key, info_path)
        self.tasks = self._read_tasks()
        self.episodes = self._read_episodes()
        self._tables: OrderedDict[Path, object] = OrderedDict()
        self._frames: OrderedDict[tuple[int, str], np.ndarray] = OrderedDict()
        self._cache_episodes = cache_episodes

    def _read_tasks(self) -> dict[int, str]:
        path = self.root / "meta" / "tasks.parquet"
        table = _read_parquet(path)
        names = table.column_names
        text_col = "task" if "task" in names else "__index_level_0__" if "__index_level_0__" in names else None
        if "task_index" not in names or text_col is None:
            raise InputError(f"{path}: needs columns task_index and task (or the task as the pandas index), "
                             f"has {names}")
        return {int(i): str(t) for i, t in zip(table["task_index"].to_pylist(), table[text_col].to_pylist(),
                                              strict=True)}

    def _read_episodes(self) -> list[dict]:
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise InputError(f"{self.root / 'meta' / 'episodes'} holds no chunk-*/file-*.parquet episode tables")
        rows = []
        for path in files:
            table = _read_parquet(path)
            needed = ["episode_index", "length", "data/chunk_index", "data/file_index"]
            needed += [f"videos/{k}/{c}" for k in self.cameras.values() if self.features[k]["dtype"] == "video"
                       for c in ("chunk_index", "file_index", "from_timestamp")]
            missing = [c for c in needed if c not in table.column_names]
            if missing:
                raise InputError(f"{path}: columns {missing} are missing")
            rows += table.to_pylist()
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _table(self, path: Path):
        if path not in self._tables:
            self._tables[path] = _read_parquet(path)
            while len(self._tables) > 2:
                self._tables.popitem(last=False)
        return self._tables[path]

    def _episode_rows(self, episode: dict):
        template = self.info.get("data_path", DATA_PATH)
        path = self.root / template.format(chunk_index=int(episode["data/chunk_index"]),
                                           file_index=int(episode["data/file_index"]))
        table = self._table(path)
        for column in ("episode_index", "frame_index", self.action_key, self.state_key):
            if column not in table.column_names:
                raise InputError(f"{path}: column {column!r} is missing")
        import pyarrow.compute as pc

        rows = table.filter(pc.equal(table["episode_index"], int(episode["episode_index"])))
        rows = rows.sort_by("frame_index")
        if rows.num_rows != int(episode["length"]):
            raise InputError(f"{path}: episode {episode['episode_index']} has {rows.num_rows} frames, its metadata "
                             f"says {episode['length']}")
        return path, rows

    def arrays(self, episode: dict, kind: str) -> np.ndarray:
        path, rows = self._episode_rows(episode)
        if kind == "dones":
            if "next.done" in rows.column_names:
                return np.asarray(rows["next.done"].to_pylist(), dtype=bool).reshape(-1)
            dones = np.zeros(rows.num_rows, dtype=bool)
            dones[-1] = True  # an episode ends at its last frame
            return dones
        key = self.action_key if kind == "actions" else self.state_key
        try:
            values = np.asarray(rows[key].to_pylist(), dtype=np.float32)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{path}: column {key!r} is not a list of numbers per frame ({exc})") from exc
        if values.ndim != 2:
            raise InputError(f"{path}: column {key!r} must hold one vector per frame, got shape {values.shape}")
        return values

    def frames(self, episode: dict, camera: str, indices) -> np.ndarray:
        key = self.cameras[camera]
        cache_key = (int(episode["episode_index"]), camera)
        if cache_key not in self._frames:
            self._frames[cache_key] = (self._decode_video(episode, key) if self.features[key]["dtype"] == "video"
                                       else self._decode_images(episode, key))
            while len(self._frames) > self._cache_episodes:
                self._frames.popitem(last=False)
        frames = self._frames[cache_key]
        return frames if indices is None else frames[list(indices)]

    def _decode_images(self, episode: dict, key: str) -> np.ndarray:
        from PIL import Image

        path, rows = self._episode_rows(episode)
        if key not in rows.column_names:
            raise InputError(f"{path}: image column {key!r} is missing")
        out = []
        for cell in rows[key].to_pylist():
            data = cell.get("bytes") if isinstance(cell, dict) else None
            if not data:
                raise InputError(f"{path}: column {key!r} holds no image bytes (image paths are not supported)")
            out.append(np.asarray(Image.open(io.BytesIO(data)).convert("RGB")))
        return np.stack(out)

    def _decode_video(self, episode: dict, key: str) -> np.ndarray:
        import av

        template = self.info.get("video_path", VIDEO_PATH)
        path = self.root / template.format(video_key=key, chunk_index=int(episode[f"videos/{key}/chunk_index"]),
                                           file_index=int(episode[f"videos/{key}/file_index"]))
        if not path.is_file():
            raise InputError(f"{path} does not exist (video of episode {episode['episode_index']}, camera {key})")
        start, length = float(episode[f"videos/{key}/from_timestamp"]), int(episode["length"])
        frames = []
        try:
            with av.open(str(path)) as container:
                stream = container.streams.video[0]
                container.seek(int(start / stream.time_base), stream=stream, backward=True)
                for frame in container.decode(stream):
                    if frame.pts is None or float(frame.pts * stream.time_base) < start - 0.5 / self.fps:
                        continue
                    frames.append(frame.to_ndarray(format="rgb24"))
                    if len(frames) == length:
                        break
        except av.error.FFmpegError as exc:
            raise InputError(f"{path} could not be decoded ({exc})") from exc
        if len(frames) != length:
            raise InputError(f"{path}: episode {episode['episode_index']} needs {length} frames from "
                             f"{start:.3f} s, the video holds {len(frames)}; it may be truncated")
        return np.stack(frames)

    def demos(self) -> list[Demo]:
        out = []
        for episode in self.episodes:
            tasks = episode.get("tasks") or []
            rows = None
            if tasks:
                task = str(tasks[0])
            else:
                _, rows = self._episode_rows(episode)
                task = self.tasks[int(rows["task_index"][0].as_py())]
            # the task groups episodes (one per task string); --keys.instruction only changes what each one says
            instruction = task
            if self.instruction_key is not None:
                if rows is None:
                    _, rows = self._episode_rows(episode)
                instruction = str(rows[self.instruction_key][0].as_py()).strip()
            out.append(Demo(str(self.root), f"episode_{int(episode['episode_index']):06d}", task, instruction,
                            int(episode["length"]), tuple(self.cameras),
                            lambda kind, e=episode: self.arrays(e, kind),
                            lambda camera, idx, e=episode: self.frames(e, camera, idx), file_instruction=task))
        return out


def read_lerobot(root: str | Path, **kwargs) -> list[Demo]:
    """Every episode of a LeRobotDataset v3 folder as a ``Demo`` (task = the episode's task string)."""
    return LeRobotV3(root, **kwargs).demos()
