"""``robomutual experiment``'s config: what the user asks of a run of a grid (the grid file, which cells, where they
run); read by the verb (``experiments.experiment``) and the launchers it makes."""

from __future__ import annotations

from dataclasses import dataclass

from robomutual.runs import RunConfig


@dataclass
class ExperimentConfig(RunConfig):
    # Short name for the run; part of the output folder's name.
    name: str = "experiment"
    # The grid file (TOML or YAML); also accepted as the first positional argument.
    grid: str | None = None
    # Run only the cells whose id matches one of these comma-separated shell-style patterns
    # (ids: suite/method/train-x/eval-y/seed-n; a training group's id, suite/method/train-x/seed-n,
    # selects all of its cells).
    only: str | None = None
    # Show progress bars.
    progress: bool = True
    # Where the cells run (robomutual.experiments.launchers): local (this machine) | ray | slurm.
    launcher: str = "local"
    # --launcher=local: processes running training groups at once (1: every cell in this process, in turn)
    workers: int = 1
    # --launcher=ray: the cluster's address (default: a Ray instance started on this machine)
    ray_address: str | None = None
    # CPUs / GPUs one training group needs on Ray or SLURM; default: the grid's [launcher] table (1 CPU, 0 GPU)
    num_cpus: float | None = None
    # GPUs one training group needs on Ray or SLURM (fractions share a GPU on Ray); default: the grid's [launcher] table
    num_gpus: float | None = None
    # An archive of this grid's finished cells (`robomutual archive`, e.g. from another machine): copied in first,
    # where this machine regenerates the same inputs (content digests), so the grid resumes from them. Also a grid
    # folder, whose trained policies come too, and one of another grid with the same settings but for its name,
    # cells, seeds, launcher and episodes: the cells both grids name are imported
    import_results: str | None = None
    # With --import_results: the archive's shared stages (the `shared/` folder `robomutual archive` wrote beside the
    # cells: encoder weights, gap statistics, embedding caches), when they are not inside the archive (a git clone
    # of one holds its text only); default: <import_results>/shared
    import_stages: str | None = None
    # With --import_results: copy the archive in and stop, running no cell (then pick the cells to run with --only;
    # without this flag, an import goes on to run every selected cell the archive lacks)
    import_only: bool = False
    # Print the grid's plan (shared stages, training groups, cells, the inputs it reads as given) after building and
    # validating every config its cells need, and stop: nothing is generated, trained or written
    plan: bool = False
    # --launcher=slurm: submit the shared-stage job and the training groups' jobs (which wait on it) and return at
    # once, neither waiting for them nor writing the report (--status shows where they stand; re-run or `robomutual
    # report` once they are done)
    detach: bool = False
    # Print where the grid folder stands and stop, running and writing nothing: each shared stage done or not, each
    # cell finished / failed / policy trained / partly trained / not started, the SLURM jobs recorded and their state
    status: bool = False
    # (--output_dir: the grid folder; default outputs/experiment/<grid name>, fixed so that a re-run resumes)
