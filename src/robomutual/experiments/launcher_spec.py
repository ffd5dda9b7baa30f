"""A grid file's ``[launcher]`` tables (where its cells run: resources, the SLURM job template, Ray's runtime_env) and
the reading of any of its tables into a dataclass, refusing unknown keys by name."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from robomutual.errors import InputError


def dataclass_from(cls, data: dict, where: str):
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputError(f"{where}: unknown keys {unknown}; allowed: {sorted(names)}")
    return cls(**data)


@dataclass
class SlurmSpec:
    """One SLURM job (per training group) of ``--launcher=slurm``; None: the [launcher] value / SLURM's default."""

    partition: str | None = None
    gpus_per_node: int | None = None  # default: [launcher] num_gpus
    cpus_per_task: int | None = None  # default: [launcher] num_cpus
    timeout_min: int = 24 * 60
    mem_gb: float | None = None
    # shell lines the job runs first (`module load cuda`, `source .venv/bin/activate`)
    setup: list[str] = field(default_factory=list)
    # any other sbatch flag, without its dashes: {account = "proj", qos = "high", constraint = "a100"}
    additional_parameters: dict = field(default_factory=dict)
    # the shared-stage job: these fields of this table changed ([launcher.slurm.stages], e.g. {timeout_min = 720});
    # its additional_parameters are merged into this table's
    stages: dict = field(default_factory=dict)


@dataclass
class RaySpec:
    """``--launcher=ray``'s job-wide settings."""

    # ray.init's runtime_env (working_dir, pip, env_vars, ...): what every task's worker process starts with
    runtime_env: dict = field(default_factory=dict)


@dataclass
class LauncherSpec:
    """What one training group (a policy, then each of its evaluations) needs from a worker, and what the shared-stage
    job (data, corpus, encoder pretraining, gap statistics, embedding caches, captions) needs."""

    num_cpus: float = 1
    num_gpus: float = 0
    stage_cpus: float | None = None  # default: num_cpus
    stage_gpus: float | None = None  # default: num_gpus
    slurm: SlurmSpec = field(default_factory=SlurmSpec)
    ray: RaySpec = field(default_factory=RaySpec)

    def stage_resources(self) -> tuple[float, float]:
        """The shared-stage job's CPUs and GPUs."""
        return (self.num_cpus if self.stage_cpus is None else self.stage_cpus,
                self.num_gpus if self.stage_gpus is None else self.stage_gpus)

    def stage_slurm(self) -> SlurmSpec:
        """The shared-stage job's template: [launcher.slurm] with [launcher.slurm.stages] applied. Its CPUs and GPUs
        are not the groups' (a group's cpus_per_task, gpus_per_node): unless the stages table sets them, they are
        stage_cpus and stage_gpus."""
        changes = dict(self.slurm.stages)
        extra = {**self.slurm.additional_parameters, **changes.pop("additional_parameters", {})}
        return replace(self.slurm, **{"cpus_per_task": None, "gpus_per_node": None, **changes}, stages={},
                       additional_parameters=extra)


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _check_slurm_table(slurm: SlurmSpec, where: str) -> None:
    if not isinstance(slurm.additional_parameters, dict) or not isinstance(slurm.setup, list):
        raise InputError(f"{where}: additional_parameters must be a table and setup a list of shell lines, not "
                         f"{slurm.additional_parameters!r} and {slurm.setup!r}")


def _slurm_from(data: object, where: str) -> SlurmSpec:
    if not isinstance(data, dict):
        raise InputError(f"{where} [launcher.slurm] must be a table, not {data!r}")
    table = dict(data)
    stages = table.pop("stages", {})
    if not isinstance(stages, dict):
        raise InputError(f"{where} [launcher.slurm.stages] must be a table of [launcher.slurm] keys, not {stages!r}")
    if "stages" in stages:
        raise InputError(f"{where} [launcher.slurm.stages]: 'stages' cannot be nested")
    slurm = dataclass_from(SlurmSpec, {**table, "stages": stages}, f"{where} [launcher.slurm]")
    _check_slurm_table(slurm, f"{where} [launcher.slurm]")
    # the stage job's own template, so that a bad key or value there is named at load time like the groups'
    _check_slurm_table(dataclass_from(SlurmSpec, stages, f"{where} [launcher.slurm.stages]"),
                       f"{where} [launcher.slurm.stages]")
    return slurm


def _ray_from(data: object, where: str) -> RaySpec:
    if not isinstance(data, dict):
        raise InputError(f"{where} [launcher.ray] must be a table, not {data!r}")
    ray = dataclass_from(RaySpec, data, f"{where} [launcher.ray]")
    env = ray.runtime_env
    if not isinstance(env, dict):
        raise InputError(f"{where} [launcher.ray]: runtime_env={env!r} must be a table such as "
                         '{working_dir = ".", pip = ["robomutual"], env_vars = {MUJOCO_GL = "egl"}}')
    env_vars = env.get("env_vars", {})
    # Ray takes only strings there; a TOML number (OMP_NUM_THREADS = 1) would fail only once the cluster starts
    if not isinstance(env_vars, dict) or not all(isinstance(v, str) for v in env_vars.values()):
        raise InputError(f"{where} [launcher.ray] runtime_env.env_vars={env_vars!r} must be a table of strings "
                         '(quote numbers: OMP_NUM_THREADS = "1")')
    return ray


def launcher_from(data: dict, where: str) -> LauncherSpec:
    table = dict(data)
    slurm = _slurm_from(table.pop("slurm", {}), where)
    ray = _ray_from(table.pop("ray", {}), where)
    spec = dataclass_from(LauncherSpec, {**table, "slurm": slurm, "ray": ray}, f"{where} [launcher]")
    if not all(_number(v) for v in (spec.num_cpus, spec.num_gpus)) or spec.num_cpus <= 0 or spec.num_gpus < 0:
        raise InputError(f"{where} [launcher]: num_cpus={spec.num_cpus} must be > 0 and num_gpus={spec.num_gpus} >= 0")
    for key in ("stage_cpus", "stage_gpus"):
        value = getattr(spec, key)
        if value is not None and (not _number(value) or value < 0 or (key == "stage_cpus" and value == 0)):
            raise InputError(f"{where} [launcher]: {key}={value!r} must be a number, > 0 for stage_cpus and >= 0 for "
                             "stage_gpus (or left out: the groups' num_cpus, num_gpus)")
    return spec
