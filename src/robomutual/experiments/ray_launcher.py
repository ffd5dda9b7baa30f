"""The Ray launcher (``--launcher=ray``): one task per training group after one stage task."""

from __future__ import annotations

from collections.abc import Iterator

from robomutual.errors import InputError
from robomutual.experiments.group_task import GridTaskError, GroupOutcome, GroupTask, Jobs, lost_outcome
from robomutual.experiments.launcher_spec import LauncherSpec
from robomutual.experiments.launchers import Launcher, import_ray

# Ray re-runs a task whose worker process or node died (never one that raised): the retry resumes the policy
# from its last checkpoint, like a re-run of the grid would.
RAY_RETRIES = 2


class RayLauncher(Launcher):
    """One ``ray.remote`` task per group with the group's resources, after one stage task with the stage job's; a
    local Ray instance or ``address``'s, started with ``[launcher.ray]`` runtime_env."""

    def __init__(self, template: GroupTask, spec: LauncherSpec, address: str | None, stage_threads: int,
                 jobs: Jobs) -> None:
        super().__init__(template, stage_threads, jobs)
        self.spec, self.address, self.submitted = spec, address, 0

    def info(self) -> dict:
        stage_cpus, stage_gpus = self.spec.stage_resources()
        return {
            "launcher": "ray",
            "workers": self.submitted,
            "ray_address": self.address or "local",
            "num_cpus": self.spec.num_cpus,
            "num_gpus": self.spec.num_gpus,
            "stage_task": self.stage_task is not None,
            "stage_cpus": stage_cpus,
            "stage_gpus": stage_gpus,
        }

    def connect(self, ray) -> bool:
        """Start (or join) Ray with the grid's runtime_env; whether this launcher started it (and so shuts it down)."""
        env = self.spec.ray.runtime_env
        if ray.is_initialized():  # a caller's (or a test's) connection is used as it is
            if env:
                raise InputError(f"[launcher.ray] runtime_env={env!r} is given, but Ray is already initialized in "
                                 "this process, with its own runtime_env: call ray.shutdown() first, or pass it there")
            return False
        try:
            ray.init(address=self.address, runtime_env=env or None)
        except (ValueError, TypeError) as exc:
            if not env:
                raise
            raise InputError(f"ray.init refused [launcher.ray] runtime_env={env!r}: {exc}") from exc
        return True

    def check_resources(self, ray) -> None:
        """Refuse tasks that this machine's Ray instance could never place: they would wait forever."""
        have = ray.cluster_resources()
        stage_cpus, stage_gpus = self.spec.stage_resources() if self.stage_task is not None else (0, 0)
        for what, cpus, gpus, keys in (("a training group", self.spec.num_cpus, self.spec.num_gpus, "num_cpus, num_gpus"),
                                       ("the stage task", stage_cpus, stage_gpus, "stage_cpus, stage_gpus")):
            if cpus > have.get("CPU", 0) or gpus > have.get("GPU", 0):
                raise InputError(
                    f"{what} asks for {cpus} CPUs and {gpus} GPUs ([launcher] {keys}), more than this machine's Ray "
                    f"instance has ({have.get('CPU', 0)} CPUs, {have.get('GPU', 0)} GPUs): it would wait forever; "
                    "lower them or pass --ray_address of a cluster"
                )

    def submit_stages(self, ray):
        """The stage task's ref, or None without one."""
        if self.stage_task is None:
            return None
        stage_cpus, stage_gpus = self.spec.stage_resources()
        return ray.remote(self.jobs.stages).options(
            num_cpus=stage_cpus, num_gpus=stage_gpus, max_retries=RAY_RETRIES, name="shared stages"
        ).remote(self.stage_task)

    def wait_for_stages(self, ray, stages, groups: list) -> None:
        """Raise, naming the stage task's error, if it failed: the group tasks waiting on it would only fail too."""
        try:
            ray.get(stages)
        except Exception as exc:  # a RayTaskError wrapping the stage job's own, or its worker's death
            for ref in groups:
                ray.cancel(ref)
            raise GridTaskError(f"the shared stages failed on Ray, so no training group ran (fix and re-run: "
                                f"finished stages are kept): {exc}") from exc

    def run(self, tasks: list[GroupTask]) -> Iterator[GroupOutcome]:
        ray = import_ray()
        started = self.connect(ray)
        try:
            if started and self.address is None:
                self.check_resources(ray)
            stages = self.submit_stages(ray)
            remote = ray.remote(self.jobs.group_after)
            refs = {
                remote.options(
                    num_cpus=self.spec.num_cpus,
                    num_gpus=self.spec.num_gpus,
                    max_retries=RAY_RETRIES,
                    name=t.training_id,
                ).remote(stages, t): t  # Ray starts each only once `stages` is ready
                for t in tasks
            }
            self.submitted = len(refs)
            if stages is not None:
                self.wait_for_stages(ray, stages, list(refs))
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    try:
                        outcome = ray.get(ref)
                    except Exception as exc:  # the worker or its node died more often than RAY_RETRIES
                        outcome = lost_outcome(refs[ref], f"its Ray task failed: {exc}")
                    yield outcome
        finally:
            if started:
                ray.shutdown()
