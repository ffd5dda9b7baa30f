"""Grid files: the cells of an experiment (suite x train modality x eval modality x method x seed) as data.

A grid file is TOML or YAML::

    name = "builtin"
    suites = ["ambiguous"]
    seeds = [0, 1, 2]
    data_root = "data"

    [data]      # demos per task, held-out prompt demos, encoder corpus demos, image size, generation processes
    [encoder]   # EncoderConfig fields + pretraining (steps, batch_size, brightness, ...) + narrow_tasks
    [policy]    # steps, batch_size, warmup_steps + PolicyConfig fields (profile, image_size, ...)
    [eval]      # episodes, max_steps, execution, workers
    [captions]  # captioner = "retrieval" (offline) | "openai" (base_url, model, api_key_env)
    [methods.my_method]   # extra methods: GapConfig fields, encoder, captions
    [launcher]  # what one training group needs on --launcher=ray|slurm: num_cpus, num_gpus; and the shared-stage
                # job: stage_cpus, stage_gpus (default: num_cpus, num_gpus)
    [launcher.slurm]      # --launcher=slurm's job template: partition, gpus_per_node, cpus_per_task, timeout_min,
                          # mem_gb, setup (shell lines run before the job), additional_parameters (any sbatch flag)
    [launcher.slurm.stages]   # the shared-stage job's changes to that template (e.g. timeout_min, mem_gb)
    [launcher.ray]        # runtime_env: ray.init's (working_dir, pip, env_vars, ...)

    [[cells]]   # every combination of the lists in one block is a cell
    train = ["visual"]
    eval = ["text", "visual"]
    method = ["robomutual", "no_collapse"]

Unknown keys are errors that name the key, so a typo never silently falls back to a default.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import asdict, dataclass, field
from pathlib import Path

from robomutual.encoders.multimodal import EncoderConfig
from robomutual.envs.tasks import ALL_SUITES, LIBERO_SUITES, get_task
from robomutual.errors import InputError
from robomutual.experiments.launcher_spec import LauncherSpec, dataclass_from, launcher_from
from robomutual.experiments.methods import BUILTIN_METHODS, Method, method_from_dict
from robomutual.policy.configuration import PolicyConfig
from robomutual.runtime import native_bf16

TRAIN_MODALITIES = ("visual", "text")
# a cell's train may also be "labelled:<fraction>": partially labelled training, that share of each task's demos
# keeping their instruction (PolicyConfig.train_modality = "labelled", text_fraction = fraction)
LABELLED_PREFIX = "labelled:"


def train_fields(train: str) -> dict[str, object]:
    """The PolicyConfig fields of a cell's ``train``: visual | text | labelled:<fraction in [0, 1]>."""
    if train in TRAIN_MODALITIES:
        return {"train_modality": train}
    if train.startswith(LABELLED_PREFIX):
        try:
            fraction = float(train[len(LABELLED_PREFIX):])
        except ValueError:
            fraction = -1.0
        if 0.0 <= fraction <= 1.0:
            return {"train_modality": "labelled", "text_fraction": fraction}
    raise InputError(f"train={train!r} is not one of {TRAIN_MODALITIES} or labelled:<fraction of the demos that "
                     "keep their instruction, 0-1> (e.g. labelled:0.1)")


def labelled_fraction(train: str) -> float:
    """The share of demos that keep their instruction in a cell's ``train``: visual 0, text 1, labelled:<f> f."""
    fields = train_fields(train)
    return {"visual": 0.0, "text": 1.0}.get(str(fields["train_modality"]), fields.get("text_fraction"))


def _check_fractions(cells: list[Cell], where: str) -> None:
    """Refuse two trains of one method that name the same labelled fraction (labelled:1 is the text policy,
    labelled:0 the visual one, labelled:0.10 labelled:0.1): a sweep over the fraction could not tell them apart."""
    named: dict[tuple[str, str, float], str] = {}
    for cell in cells:
        train = named.setdefault((cell.suite, cell.method, labelled_fraction(cell.train)), cell.train)
        if train != cell.train:
            raise InputError(f"{where}: method {cell.method!r} trains {train!r} and {cell.train!r}, the same share of "
                             "labelled demos: keep one (train = \"text\" for all of them, \"visual\" for none)")
# blind: the control without a prompt (the policy's learned null goal, or a zero goal without goal dropout)
EVAL_MODALITIES = ("visual", "text", "paraphrase", "blind")
# A prompt may carry a variant, evaluated with the cell's trained policy (no retraining): "<prompt>:wrong", the wrong
# control (the prompt of another task of the same family), or "<prompt>:bank" / "<prompt>:paired", the prompt
# projected onto the policy's training goals (robomutual.policy.goal_bank; ProjectionConfig.mode)
EVAL_VARIANTS = ("wrong", "bank", "paired")


def eval_fields(ev: str) -> dict[str, str]:
    """The EvalConfig fields of a cell's ``eval`` (see EVAL_MODALITIES, EVAL_VARIANTS): prompt, control, projection."""
    if ev == "blind":
        return {"prompt": "visual", "control": "blind", "projection": "none"}
    prompt, _, variant = ev.partition(":")
    if prompt in EVAL_MODALITIES and prompt != "blind" and (variant in EVAL_VARIANTS or ev == prompt):
        return {"prompt": prompt, "control": "wrong" if variant == "wrong" else "matched",
                "projection": variant if variant in ("bank", "paired") else "none"}
    raise InputError(f"eval={ev!r} is not one of {EVAL_MODALITIES}, or visual|text|paraphrase:<variant> with a "
                     f"variant of {EVAL_VARIANTS} (e.g. text:bank, visual:wrong)")
# 8 corpus tasks in neither the `ambiguous` nor the `mt10` suite: the narrow encoder's whole corpus
NARROW_TASKS = ("button-press", "coffee-button", "dial-turn", "hammer", "lever-pull", "plate-slide", "sweep",
                "shelf-place")
PRETRAIN_KEYS = ("steps", "batch_size", "brightness", "crop_scale_min", "bf16", "channels_last", "logit_scale",
                 "lr", "loss", "mask_same_instruction", "mask_same_task", "learn_logit_scale", "endpoint_prob", "center_text", "recipe",
                 "sibling_share", "sibling_scenes")


@dataclass(frozen=True)
class Cell:
    suite: str
    train: str
    eval: str
    method: str
    seed: int
    # evaluation episodes per task; None: [eval] episodes. Not part of the identity: where two blocks name the
    # same cell, the first block's count is used
    episodes: int | None = field(default=None, compare=False)

    @property
    def id(self) -> str:
        return f"{self.suite}/{self.method}/train-{self.train}/eval-{self.eval}/seed-{self.seed}"

    @property
    def training_id(self) -> str:
        """Cells that differ only in their eval modality share one trained policy."""
        return f"{self.suite}/{self.method}/train-{self.train}/seed-{self.seed}"


@dataclass
class DataSpec:
    num_demos: int = 50
    # the quickstart's counts: grids and the quickstart share data_root's folders, and a finished file with
    # fewer demos than asked is refused (one with more would be read whole)
    prompt_demos: int = 10
    corpus_demos: int = 10
    image_size: int = 96
    workers: int = 2
    # a subset of the suite's tasks (default: all), and of the corpus tasks (default: all of mt50)
    tasks: list[str] | None = None
    corpus_tasks: list[str] | None = None
    # Users' datasets (any reader format), per suite: required for LIBERO suites, which have no experts.
    # Visual prompts come from prompt_datasets[suite], else (the paper's LIBERO protocol) from the training demos.
    datasets: dict[str, str] = field(default_factory=dict)
    prompt_datasets: dict[str, str] = field(default_factory=dict)
    # The encoder's pretraining corpus; default: the built-in MT50 corpus, generated under data_root.
    corpus: str | None = None


@dataclass
class EncoderSpec:
    config: EncoderConfig = field(default_factory=lambda: EncoderConfig(visual="resnet18", image_size=64))
    pretrain: dict = field(default_factory=lambda: {"steps": 600, "batch_size": 64, "brightness": 0.0,
                                                    "crop_scale_min": 0.8, "bf16": native_bf16(),
                                                    "channels_last": True})
    narrow_tasks: list[str] = field(default_factory=lambda: list(NARROW_TASKS))
    # With steps = 0 nothing is pretrained: the configured encoder is used as it is (a DecisionNCE / CLIP
    # checkpoint through clip_checkpoint), and the narrow encoder is the same config with these fields changed
    # (e.g. {clip_checkpoint = "decisionnce_epick.pth"}).
    narrow_overrides: dict = field(default_factory=dict)

    @property
    def pretrained(self) -> bool:
        return int(self.pretrain["steps"]) == 0

    def given_config(self, kind: str) -> EncoderConfig:
        """The config of a given (not pretrained) ``kind`` encoder: the narrow one is the broad one with
        ``narrow_overrides`` applied, refused without them (it would equal the broad one)."""
        if kind != "narrow":
            return self.config
        if not self.narrow_overrides:
            raise InputError("encoder.steps = 0 with the narrow method needs encoder.narrow_overrides "
                             "(e.g. the narrow checkpoint): otherwise narrow == broad")
        return EncoderConfig(**{**asdict(self.config), **self.narrow_overrides})


@dataclass
class PolicySpec:
    config: dict = field(default_factory=lambda: {"profile": "cpu"})
    steps: int = 1000
    batch_size: int = 64
    warmup_steps: int | None = None
    # steps per train modality where they differ (the paper: 100k on visual goals, 50k on text)
    steps_by_train: dict[str, int] = field(default_factory=dict)
    # oversample the first `early_frames` steps of the demos: that share of every batch (the quickstart's
    # recipe, and the built-in grids': 0.25)
    early_frames: int = 12
    early_fraction: float = 0.0
    # EMA of the weights and its warm-up power (TrainConfig.ema / ema_power; the quickstart's: 0.9999, 0.75)
    ema: float = 0.0
    ema_power: float = 0.0

    def steps_for(self, train: str) -> int:
        return int(self.steps_by_train.get(train, self.steps))

    def policy_config(self) -> PolicyConfig:
        return PolicyConfig(**self.config)  # validated here, at load time


@dataclass
class EvalSpec:
    episodes: int = 4
    max_steps: int = 150
    # receding horizon: one policy call per chunk, 6x fewer than temporal ensembling
    execution: str = "receding"
    workers: int = 2
    # rendered image size; default data.image_size (set it to the dataset's size for LIBERO: 128)
    image_size: int | None = None
    # which success a cell reports: any (at any step: LIBERO's official protocol) | last (at the last step:
    # the Robo-MUTUAL code's); both are kept in each cell's result
    success: str = "any"
    # end an episode once its any-step outcome is fixed (as the quickstart; only success "any" is then known)
    early_stop: bool = False


@dataclass
class CaptionSpec:
    # retrieval: nearest text of a vocabulary without the suite's instructions (offline) | openai: a VLM endpoint
    captioner: str = "retrieval"
    base_url: str | None = None
    model: str | None = None
    api_key_env: str = "OPENAI_API_KEY"


@dataclass
class Grid:
    name: str
    cells: list[Cell]
    methods: dict[str, Method]
    suites: list[str] = field(default_factory=lambda: ["ambiguous"])
    seeds: list[int] = field(default_factory=lambda: [0])
    data_root: Path = Path("data")
    data: DataSpec = field(default_factory=DataSpec)
    encoder: EncoderSpec = field(default_factory=EncoderSpec)
    policy: PolicySpec = field(default_factory=PolicySpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    captions: CaptionSpec = field(default_factory=CaptionSpec)
    source: Path | None = None
    launcher: LauncherSpec = field(default_factory=LauncherSpec)


def cell_episodes(grid: Grid, cell: Cell) -> int:
    """Evaluation episodes per task of a cell: its block's count, else the grid's [eval] episodes."""
    return int(cell.episodes or grid.eval.episodes)


def _as_list(value: object, key: str, where: str) -> list:
    values = value if isinstance(value, list) else [value]
    if not values:
        raise InputError(f"{where}: {key} must not be empty")
    return values


def read_grid_file(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(f"grid file {path} does not exist")
    if path.suffix == ".toml":
        return tomllib.loads(path.read_text())
    if path.suffix in (".yaml", ".yml"):
        import yaml

        data = yaml.safe_load(path.read_text())
        if not isinstance(data, dict):
            raise InputError(f"{path}: a grid file must be a mapping at the top level")
        return data
    raise InputError(f"grid file {path} must end in .toml, .yaml or .yml")


def parse_grid(data: dict, source: Path | None = None) -> Grid:
    where = str(source or "grid")
    data = dict(data)
    allowed = {"name", "suites", "seeds", "data_root", "data", "encoder", "policy", "eval", "captions", "methods",
               "launcher", "cells"}
    unknown = sorted(set(data) - allowed)
    if unknown:
        raise InputError(f"{where}: unknown top-level keys {unknown}; allowed: {sorted(allowed)}")
    if "name" not in data or "cells" not in data:
        raise InputError(f"{where}: a grid needs `name` and at least one [[cells]] block")
    suites = [str(s) for s in _as_list(data.get("suites", ["ambiguous"]), "suites", where)]
    for suite in suites:
        if suite not in ALL_SUITES:
            raise InputError(f"{where}: suite {suite!r} is not one of {ALL_SUITES}")
    seeds = [int(s) for s in _as_list(data.get("seeds", [0]), "seeds", where)]

    data_spec = dataclass_from(DataSpec, data.get("data", {}), f"{where} [data]")
    for suite in suites:
        if suite in LIBERO_SUITES and suite not in data_spec.datasets:
            raise InputError(f"{where}: suite {suite!r} needs its demos under [data] datasets.{suite} = <folder of "
                             "LIBERO HDF5 files or a LeRobot v3 folder>: LIBERO has no scripted experts")
    for suite in suites:
        for task in data_spec.tasks or []:
            get_task(suite, task)  # raises with the suite's task list

    enc = dict(data.get("encoder", {}))
    narrow = [str(t) for t in enc.pop("narrow_tasks", NARROW_TASKS)]
    narrow_overrides = dict(enc.pop("narrow_overrides", {}))
    pretrain = {**EncoderSpec().pretrain, **{k: enc.pop(k) for k in list(enc) if k in PRETRAIN_KEYS}}
    encoder_config = dataclass_from(EncoderConfig, {"visual": "resnet18", "image_size": 64, **enc},
                                     f"{where} [encoder]")
    encoder = EncoderSpec(encoder_config, pretrain, narrow, narrow_overrides)
    if encoder.pretrained:
        dataclass_from(EncoderConfig, {**asdict(encoder_config), **narrow_overrides}, f"{where} [encoder] narrow_overrides")

    pol = dict(data.get("policy", {}))
    loop_keys = ("steps", "batch_size", "warmup_steps", "steps_by_train", "early_frames", "early_fraction", "ema",
                 "ema_power")
    policy = PolicySpec({k: v for k, v in pol.items() if k not in loop_keys},
                        int(pol.get("steps", 1000)), int(pol.get("batch_size", 64)), pol.get("warmup_steps"),
                        {str(k): int(v) for k, v in pol.get("steps_by_train", {}).items()},
                        int(pol.get("early_frames", PolicySpec.early_frames)),
                        float(pol.get("early_fraction", PolicySpec.early_fraction)),
                        float(pol.get("ema", 0.0)), float(pol.get("ema_power", 0.0)))
    if not 0.0 <= policy.early_fraction < 1.0 or policy.early_frames < 1:
        raise InputError(f"{where} [policy]: early_fraction={policy.early_fraction} must be in [0, 1) and "
                         f"early_frames={policy.early_frames} >= 1")
    unknown = sorted(set(policy.steps_by_train) - set(TRAIN_MODALITIES))
    if unknown:
        raise InputError(f"{where} [policy] steps_by_train: {unknown} are not train modalities {TRAIN_MODALITIES}")
    if "profile" not in policy.config:
        policy.config["profile"] = "cpu"
    try:
        policy.policy_config()
    except TypeError as exc:
        raise InputError(f"{where} [policy]: {exc}") from exc
    eval_spec = dataclass_from(EvalSpec, data.get("eval", {}), f"{where} [eval]")
    if eval_spec.success not in ("any", "last"):
        raise InputError(f"{where} [eval]: success={eval_spec.success!r} must be 'any' or 'last'")
    if eval_spec.early_stop and eval_spec.success != "any":
        raise InputError(f"{where} [eval]: early_stop = true ends episodes before their last step, so success must "
                         "be 'any'")
    captions = dataclass_from(CaptionSpec, data.get("captions", {}), f"{where} [captions]")
    if captions.captioner not in ("retrieval", "openai"):
        raise InputError(f"{where} [captions]: captioner={captions.captioner!r} must be 'retrieval' or 'openai'")
    if captions.captioner == "openai" and not (captions.base_url and captions.model):
        raise InputError(f"{where} [captions]: captioner='openai' needs base_url and model")

    methods = dict(BUILTIN_METHODS)
    for name, spec in data.get("methods", {}).items():
        methods[name] = method_from_dict(name, spec)

    blocks = data["cells"]
    if not isinstance(blocks, list) or not blocks:
        raise InputError(f"{where}: `cells` must be a list of blocks with train, eval and method")
    cells: list[Cell] = []
    for i, block in enumerate(blocks):
        bw = f"{where} cells[{i}]"
        unknown = sorted(set(block) - {"train", "eval", "method", "seeds", "episodes"})
        if unknown:
            raise InputError(f"{bw}: unknown keys {unknown}; a block has train, eval, method and optionally seeds "
                             "and episodes (per task)")
        block_seeds = [int(s) for s in _as_list(block.get("seeds", seeds), "seeds", bw)]
        episodes = block.get("episodes")
        if episodes is not None and (isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1):
            raise InputError(f"{bw}: episodes={episodes!r} must be a positive integer (evaluation episodes per task)")
        trains = _as_list(block.get("train", TRAIN_MODALITIES[0]), "train", bw)
        evals = _as_list(block.get("eval", []), "eval", bw)
        names = _as_list(block.get("method", "robomutual"), "method", bw)
        for train, ev, name in itertools.product(trains, evals, names):
            try:
                train_fields(train)
            except InputError as exc:
                raise InputError(f"{bw}: {exc}") from None
            try:
                eval_fields(ev)
            except InputError as exc:
                raise InputError(f"{bw}: {exc}") from None
            if name not in methods:
                raise InputError(f"{bw}: unknown method {name!r}; known: {sorted(methods)} "
                                 "(or define it under [methods.<name>])")
            if methods[name].captions and train != "text":
                raise InputError(f"{bw}: method {name!r} trains on synthetic captions, so its train must be 'text'")
            cells += [Cell(suite, train, ev, name, seed, episodes) for suite in suites for seed in block_seeds]
    unique: dict[Cell, Cell] = {}
    for cell in cells:
        first = unique.setdefault(cell, cell)
        if first.episodes != cell.episodes:
            raise InputError(f"{where}: cell {cell.id} is in two blocks with different episodes ({first.episodes} "
                             f"and {cell.episodes}; None: [eval] episodes): give it one count")
    unique = list(unique)
    _check_fractions(unique, where)
    return Grid(str(data["name"]), unique, methods, suites, seeds, Path(data.get("data_root", "data")), data_spec,
                encoder, policy, eval_spec, captions, source, launcher_from(data.get("launcher", {}), where))


def load_grid(path: str | Path) -> Grid:
    return parse_grid(read_grid_file(path), Path(path))
