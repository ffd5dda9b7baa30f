"""A grid's plan: its shared stages and training groups, every config a cell needs built and validated, nothing run.

    robomutual experiment grids/libero_paper.toml --plan      # prints the plan, generates and trains nothing

Parsing a grid file checks its keys; planning goes further and builds what each stage and cell would run with
(the pretraining config, the policy config with the method's gap settings, the evaluation config, the captioner's
vocabulary), so a file whose cells cannot run fails here, in a second, instead of hours into a grid. Inputs that
must already exist on disk (a user's datasets, a given encoder checkpoint) are listed with whether they do: a plan
made on another machine than the grid's still validates the file.
"""

from __future__ import annotations

import fnmatch
from dataclasses import dataclass, field
from pathlib import Path

from robomutual.errors import InputError
from robomutual.eval.run import EvalConfig
from robomutual.experiments import layout
from robomutual.experiments.grid import Cell, Grid, cell_episodes, eval_fields, train_fields
from robomutual.policy.configuration import PolicyConfig
from robomutual.prompt_projection import ProjectionConfig


@dataclass(frozen=True)
class Stage:
    """A shared stage: what it is, and the marker (relative to the grid folder) its finished run writes."""

    name: str
    marker: str


@dataclass
class Plan:
    # shared stages, in an order they can be computed in (each after the stages it reads), each once
    stages: list[Stage] = field(default_factory=list)
    groups: dict[str, list[str]] = field(default_factory=dict)  # training id -> the ids of its evaluated cells
    inputs: dict[str, bool] = field(default_factory=dict)  # files the grid reads as given -> whether they exist

    def add_stage(self, name: str, marker: str) -> None:
        if all(s.marker != marker for s in self.stages):  # a stage shared by several suites or kinds is one stage
            self.stages.append(Stage(name, marker))

    def lines(self) -> list[str]:
        out = [f"{len(self.stages)} shared stages:", *(f"  {s.name}" for s in self.stages),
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


def cell_policy_config(grid: Grid, cell: Cell) -> PolicyConfig:
    """The policy a cell's training group trains: the grid's [policy] with the cell's modality and method's gap."""
    policy = grid.policy.policy_config()
    for name, value in train_fields(cell.train).items():
        setattr(policy, name, value)
    policy.gap = grid.methods[cell.method].gap
    return policy


def cell_eval_config(grid: Grid, cell: Cell, **run: object) -> EvalConfig:
    """How a cell is evaluated (the grid's [eval] for its suite, prompt, control and seed); ``run``: the paths and
    settings of this run (policy, prompt_dataset, output_dir, ...)."""
    fields = eval_fields(cell.eval)  # what the evaluated prompt is, in `robomutual eval`'s terms
    return EvalConfig(suite=cell.suite, tasks=grid.data.tasks, prompt=fields["prompt"], control=fields["control"],
                      projection=ProjectionConfig(mode=fields["projection"]),
                      episodes=cell_episodes(grid, cell), max_steps=grid.eval.max_steps, early_stop=grid.eval.early_stop,
                      image_size=grid.eval.image_size or grid.data.image_size, execution=grid.eval.execution,
                      workers=grid.eval.workers, seed=cell.seed, **run)


def _check_cell(grid: Grid, cell: Cell) -> None:
    policy = cell_policy_config(grid, cell)
    config = cell_eval_config(grid, cell, policy="<planned>")
    given = cell.suite in grid.data.datasets
    if (config.prompt == "visual" and config.projection.mode != "none" and policy.train_modality != "visual"
            and given and cell.suite not in grid.data.prompt_datasets):
        # evaluation refuses it (policy.goal_bank would look the prompts up among the training goals): before training
        raise InputError(f"cell {cell.id}: projected visual prompts of a policy trained on text (or partly) come from "
                         f"{cell.suite}'s training demos (no data.prompt_datasets.{cell.suite}), where projection "
                         "would find each prompt's own instruction; give held-out prompt demos or drop the cell")


def plan_grid(grid: Grid, cells: list[Cell] | None = None) -> Plan:
    """The plan of ``cells`` (default: all of the grid's); raises ``InputError`` naming the first one that cannot run.
    Its stages are exactly the shared stages GridRunner computes for these cells, each with its marker."""
    from robomutual.pretrain.train import PretrainConfig

    cells = grid.cells if cells is None else cells
    plan = Plan()
    used_suites = sorted({c.suite for c in cells}, key=grid.suites.index)
    methods = {c.method: grid.methods[c.method] for c in cells}
    encoders = sorted({m.encoder_kind for m in methods.values()})
    for suite in used_suites:
        if suite in grid.data.datasets:
            for path in {grid.data.datasets[suite], grid.data.prompt_datasets.get(suite, grid.data.datasets[suite])}:
                plan.inputs[path] = Path(path).exists()
        else:
            plan.add_stage(f"data: {suite} demos and prompt demos (generated)", layout.data_marker(suite))
    # a pretrained encoder reads its corpus, and so do gap statistics fitted on a corpus the grid names
    needs_corpus = not grid.encoder.pretrained or bool(grid.data.corpus)
    if needs_corpus:
        if grid.data.corpus:
            plan.inputs[grid.data.corpus] = Path(grid.data.corpus).exists()
        else:
            plan.add_stage("data: the encoder corpus (generated)", layout.CORPUS_MARKER)
    for kind in encoders:
        marker = layout.encoder_marker(kind)
        if grid.encoder.pretrained:
            checkpoint = grid.encoder.given_config(kind).clip_checkpoint
            if checkpoint:
                plan.inputs[str(checkpoint)] = Path(checkpoint).exists()
            plan.add_stage(f"encoder {kind}: given weights, not pretrained", marker)
        else:
            PretrainConfig(datasets=["<corpus>"], encoder=grid.encoder.config, **grid.encoder.pretrain)
            plan.add_stage(f"encoder {kind}: pretrained {grid.encoder.pretrain['steps']} steps", marker)
    for suite in used_suites:
        # a suite's stages serve only the methods of its own cells (a selection need not be every suite x method)
        suite_methods = [grid.methods[c.method] for c in cells if c.suite == suite]
        suite_encoders = sorted({m.encoder_kind for m in suite_methods})
        suite_kinds = sorted({m.embedding_kind for m in suite_methods})
        for kind in suite_encoders:
            plan.add_stage(f"embeddings: {suite} with the {kind} encoder",
                           layout.marker_of(layout.embeddings_file(suite, kind)))
        if "captioned" in suite_kinds:
            _check_captioner(grid, suite)
            plan.add_stage(f"captions: {suite} ({grid.captions.captioner} captioner)",
                           layout.marker_of(layout.embeddings_file(suite, "captioned")))
        for kind in suite_kinds:
            marker = layout.marker_of(layout.gap_stats_file(grid, suite, kind))
            where = f"{suite}'s embeddings" if layout.gap_stats_on_suite(grid, kind) else f"the {kind} encoder's corpus"
            plan.add_stage(f"gap statistics: {kind} policies, fitted on {where}", marker)
    for cell in cells:
        try:
            _check_cell(grid, cell)
        except InputError as exc:
            raise InputError(f"cell {cell.id}: {exc}") from exc
        plan.groups.setdefault(cell.training_id, []).append(cell.id)
    return plan


def select_cells(cells: list[Cell], only: str | None) -> list[Cell]:
    """The cells that ``only``'s comma-separated shell-style patterns select (all cells without ``only``).

    A pattern selects the cells whose id it matches; one that matches no cell id is tried against the training
    groups' ids (``suite/method/train-x/seed-n``, as ``--plan`` and ``--import_only`` list them) and selects every
    evaluation cell of the groups it matches. Cell ids come first so that a pattern aimed at cells (``*visual/seed-0``)
    keeps selecting only those cells, never whole trainings.
    """
    if not only:
        return cells
    patterns = [p.strip() for p in only.split(",") if p.strip()]
    chosen_ids: set[str] = set()
    for pattern in patterns:
        by_cell = {c.id for c in cells if fnmatch.fnmatchcase(c.id, pattern)}
        chosen_ids |= by_cell or {c.id for c in cells if fnmatch.fnmatchcase(c.training_id, pattern)}
    chosen = [c for c in cells if c.id in chosen_ids]
    if not chosen:
        raise InputError(f"no cell id or training group matches {patterns}; cell ids look like {cells[0].id!r}, "
                         f"training groups like {cells[0].training_id!r}")
    return chosen
