"""A grid's plan: its shared stages and training groups, every config a cell needs built and validated, nothing run.

    robomutual experiment grids/libero_paper.toml --plan      # prints the plan, generates and trains nothing

Parsing a grid file checks its keys; planning goes further and builds what each stage and cell would run with
(the pretraining config, the policy config with the method's gap settings, the evaluation config, the captioner's
vocabulary), so a file whose cells cannot run fails here, in a second, instead of hours into a grid. Inputs that
must already exist on disk (a user's datasets, a given encoder checkpoint) are listed with whether they do: a plan
made on another machine than the grid's still validates the file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from robomutual.errors import InputError
from robomutual.eval.run import EvalConfig
from robomutual.experiments.grid import Cell, Grid
from robomutual.policy.configuration import PolicyConfig

# what an evaluated prompt is, in `robomutual eval`'s terms (the runner uses the same table)
PROMPT_OF_EVAL = {"visual": ("visual", "matched"), "text": ("text", "matched"),
                  "paraphrase": ("paraphrase", "matched"), "blind": ("visual", "blind")}


@dataclass
class Plan:
    stages: list[str] = field(default_factory=list)  # shared stages, in the order they are computed
    groups: dict[str, list[str]] = field(default_factory=dict)  # training id -> the ids of its evaluated cells
    inputs: dict[str, bool] = field(default_factory=dict)  # files the grid reads as given -> whether they exist

    def lines(self) -> list[str]:
        out = [f"{len(self.stages)} shared stages:", *(f"  {s}" for s in self.stages),
               f"{len(self.groups)} training groups, {sum(map(len, self.groups.values()))} cells:"]
        for group, cells in self.groups.items():
            out += [f"  {group}", *(f"    {c}" for c in cells)]
        if self.inputs:
            out.append("inputs the grid reads as given:")
            out += [f"  {path} ({'found' if found else 'MISSING here'})" for path, found in self.inputs.items()]
        return out


def _check_captioner(grid: Grid, suite: str) -> None:
    if grid.captions.captioner == "retrieval":
        from robomutual.experiments.captions import caption_vocabulary

        caption_vocabulary(suite)  # refuses a suite whose tasks the offline captioner cannot name


def cell_episodes(grid: Grid, cell: Cell) -> int:
    """Evaluation episodes per task of a cell: its block's count, else the grid's [eval] episodes."""
    return int(cell.episodes or grid.eval.episodes)


def cell_policy_config(grid: Grid, cell: Cell) -> PolicyConfig:
    """The policy a cell's training group trains: the grid's [policy] with the cell's modality and method's gap."""
    policy = grid.policy.policy_config()
    policy.train_modality, policy.gap = cell.train, grid.methods[cell.method].gap
    return policy


def cell_eval_config(grid: Grid, cell: Cell, **run: object) -> EvalConfig:
    """How a cell is evaluated (the grid's [eval] for its suite, prompt, control and seed); ``run``: the paths and
    settings of this run (policy, prompt_dataset, output_dir, ...)."""
    prompt, control = PROMPT_OF_EVAL[cell.eval]
    return EvalConfig(suite=cell.suite, tasks=grid.data.tasks, prompt=prompt, control=control,
                      episodes=cell_episodes(grid, cell), max_steps=grid.eval.max_steps, early_stop=grid.eval.early_stop,
                      image_size=grid.eval.image_size or grid.data.image_size, execution=grid.eval.execution,
                      workers=grid.eval.workers, seed=cell.seed, **run)


def _check_cell(grid: Grid, cell: Cell) -> None:
    cell_policy_config(grid, cell)
    cell_eval_config(grid, cell, policy="<planned>")


def plan_grid(grid: Grid, cells: list[Cell] | None = None) -> Plan:
    """The plan of ``cells`` (default: all of the grid's); raises ``InputError`` naming the first one that cannot run."""
    from robomutual.pretrain.train import PretrainConfig

    cells = grid.cells if cells is None else cells
    plan = Plan()
    used_suites = sorted({c.suite for c in cells}, key=grid.suites.index)
    methods = {c.method: grid.methods[c.method] for c in cells}
    encoders = sorted({"broad" if m.captions else m.encoder for m in methods.values()})
    for suite in used_suites:
        if suite in grid.data.datasets:
            for path in {grid.data.datasets[suite], grid.data.prompt_datasets.get(suite, grid.data.datasets[suite])}:
                plan.inputs[path] = Path(path).exists()
        else:
            plan.stages.append(f"data: {suite} demos and prompt demos (generated)")
    needs_corpus = not grid.encoder.pretrained
    if needs_corpus:
        if grid.data.corpus:
            plan.inputs[grid.data.corpus] = Path(grid.data.corpus).exists()
        else:
            plan.stages.append("data: the encoder corpus (generated)")
    for kind in encoders:
        if grid.encoder.pretrained:
            checkpoint = grid.encoder.given_config(kind).clip_checkpoint
            if checkpoint:
                plan.inputs[str(checkpoint)] = Path(checkpoint).exists()
            plan.stages.append(f"encoder {kind}: given weights, not pretrained")
        else:
            PretrainConfig(datasets=["<corpus>"], encoder=grid.encoder.config, **grid.encoder.pretrain)
            plan.stages.append(f"encoder {kind}: pretrained {grid.encoder.pretrain['steps']} steps")
    for suite in used_suites:
        for kind in encoders:
            plan.stages.append(f"embeddings: {suite} with the {kind} encoder")
        if any(m.captions for m in methods.values()):
            _check_captioner(grid, suite)
            plan.stages.append(f"captions: {suite} ({grid.captions.captioner} captioner)")
    for cell in cells:
        try:
            _check_cell(grid, cell)
        except InputError as exc:
            raise InputError(f"cell {cell.id}: {exc}") from exc
        plan.groups.setdefault(cell.training_id, []).append(cell.id)
    return plan
