"""What computing a grid means: its shared stages and its cells, into the grid folder (``experiments.layout``).

Shared once per grid, under <grid folder>/shared: the datasets (kept under data_root, so the quickstart's are
reused), the broad and the narrow encoder, each suite's embedding cache, the synthetic captions. Per training
(method x train modality x seed): one policy, shared by its eval modalities. Per cell: one evaluation and its
``result.json``. Every stage writes a marker when it finishes; a re-run skips finished stages and cells, and a
policy killed mid-training resumes from its last checkpoint, so killing the grid at any point loses at most
one checkpoint interval. The verb that drives it is ``experiments.experiment``; where cells run,
``experiments.launchers``.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from robomutual.data.embeddings import EmbeddingSet
from robomutual.embed import embed_dataset
from robomutual.encoders.multimodal import MultimodalEncoder
from robomutual.envs.benchmark_data import CORPUS_SUITE, BenchmarkData, generate_corpus, prepare_suite
from robomutual.errors import InputError
from robomutual.eval.run import evaluate
from robomutual.experiments.archive import content_digest, environment
from robomutual.experiments.captions import (
    OpenAICaptioner,
    caption_accuracy,
    caption_vocabulary,
    captioned_embeddings,
    excluded_texts,
    normalize_instruction,
    retrieval_captions,
)
from robomutual.experiments.grid import Cell, Grid
from robomutual.experiments.layout import (
    CORPUS_GENERATION,
    CORPUS_MARKER,
    EVAL_INFO,
    RESULT,
    TRAIN_DONE,
    GridLayout,
    data_marker,
    embeddings_file,
    encoder_folder,
    encoder_marker,
    gap_stats_file,
    gap_stats_on_suite,
    marker_of,
    once,
    read_result,
    write_json,
)
from robomutual.experiments.plan import Stage, cell_eval_config, cell_policy_config, plan_grid
from robomutual.gap.report import fit_stats
from robomutual.gap.stats import GapStats
from robomutual.policy.train import TrainConfig, train
from robomutual.pretrain.train import PretrainConfig, pretrain
from robomutual.runtime import resolve_device


class Dispatcher(Protocol):
    """What ``GridRunner.run`` asks of a launcher (``experiments.launchers``): it is given the groups, and never
    imports the runner."""

    def prepare_stages(self, cells: list[Cell], missing: list[Stage]) -> None: ...

    def dispatch(self, groups: list[list[Cell]], on_result: Callable[[dict], None]) -> None: ...


class GridRunner(GridLayout):
    """Computes a grid's shared stages and cells into its folder (``GridLayout``)."""

    def __init__(self, grid: Grid, root: Path, threads: int | None = None, show_progress: bool = True,
                 device: str = "auto") -> None:
        super().__init__(grid, root)
        self.threads, self.show_progress = threads, show_progress
        # where the stages run the encoder (runtime.resolve_device: auto is CUDA when torch sees a GPU); training
        # and evaluation pick theirs the same way
        self.device = device
        self._digests: dict[str, str] = {}

    def _encoder(self, encoder_dir: Path) -> MultimodalEncoder:
        """The saved encoder on the stage's device: a stage job given GPUs embeds on one, not on its CPUs (the
        embedding files are saved from the CPU either way)."""
        return MultimodalEncoder.load(encoder_dir).to(resolve_device(self.device))

    # --- shared stages --------------------------------------------------------------------------------
    def data(self, suite: str) -> BenchmarkData:
        """The suite's training and prompt demos: a user's dataset where the grid names one, else generated."""
        g = self.grid
        # the corpus is its own stage (a user's, or generated once for every suite), computed where an encoder or
        # its gap statistics read it, never for a suite's data: a given encoder without data.corpus reads none
        if suite in g.data.datasets:
            demos = Path(g.data.datasets[suite])
            return BenchmarkData(demos, Path(g.data.prompt_datasets.get(suite, demos)), self.corpus_path())
        generated = BenchmarkData.at(g.data_root, suite, g.data.image_size)
        data = BenchmarkData(generated.demos, generated.prompts, self.corpus_path())
        once(self.root / data_marker(suite), lambda: prepare_suite(
            data, suite, g.data.num_demos, g.data.prompt_demos, g.data.image_size, 0, g.data.workers,
            self.shared / suite, tasks=g.data.tasks))
        return data

    def corpus_path(self) -> Path:
        """Where the encoder corpus is (a user's data.corpus, else the generated one), computed or not."""
        g = self.grid
        if g.data.corpus:
            return Path(g.data.corpus)
        return BenchmarkData.at(g.data_root, CORPUS_SUITE, g.data.image_size).corpus

    def corpus(self) -> Path:
        """The encoder corpus, generated first unless the grid names one."""
        g = self.grid
        corpus = self.corpus_path()
        if g.data.corpus:
            return corpus
        once(self.root / CORPUS_MARKER, lambda: generate_corpus(
            corpus, g.data.corpus_demos, 0, g.data.image_size, g.data.workers, self.root / CORPUS_GENERATION,
            tasks=g.data.corpus_tasks))
        return corpus

    def encoder_corpus(self, kind: str) -> list[Path]:
        """What the ``kind`` encoder is pretrained on (the broad one: the whole corpus; the narrow one: its
        tasks' files), and what its gap statistics are fitted on (the paper's D_O)."""
        corpus = self.corpus()
        if kind != "narrow":
            return [corpus]
        files = [corpus / f"{t}_demo.hdf5" for t in self.grid.encoder.narrow_tasks]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise InputError(f"the narrow encoder's corpus files are missing: {missing}; its tasks "
                             f"(encoder.narrow_tasks) must be among the corpus tasks (data.corpus_tasks)")
        return files

    def encoder_dir(self, kind: str) -> Path:
        g = self.grid
        out = self.root / encoder_folder(kind)
        datasets = [] if g.encoder.pretrained else [str(f) for f in self.encoder_corpus(kind)]

        def work() -> dict:
            if g.encoder.pretrained:  # a given checkpoint, used as it is
                config = g.encoder.given_config(kind)
                MultimodalEncoder(config).save(out / "encoder")
                return {"encoder": str(out / "encoder"), "pretrained": False, "config": asdict(config)}
            resume = str(out) if (out / "checkpoints" / "last").exists() else None
            p = g.encoder.pretrain
            pretrain(PretrainConfig(datasets=datasets, encoder=g.encoder.config, output_dir=out, threads=self.threads,
                                    seed=0, preload=True, num_workers=0, resume=resume, progress=self.show_progress,
                                    save_every=max(1, int(p["steps"]) // 4), **p))
            return {"encoder": str(out / "encoder"), "datasets": datasets}

        once(self.root / encoder_marker(kind), work)
        return out / "encoder"

    def gap_stats(self, suite: str, kind: str) -> Path:
        """The gap statistics a ``kind`` policy trains with (the paper's D_O): fitted on the encoder's
        pretraining corpus (training texts only, never the suite's demos). Two exceptions, recorded in the marker:
        synthetic-caption policies use their captioned embeddings (visual goals + captions: no real
        instruction), and a given pretrained encoder (encoder.steps = 0) without a data.corpus uses the suite's
        embedding cache (training texts only), as there is no corpus it was trained on here."""
        g = self.grid
        path = self.root / gap_stats_file(g, suite, kind)
        if gap_stats_on_suite(g, kind):
            source = self.embeddings(suite, kind)

            def work() -> dict:
                emb = EmbeddingSet.load(source)
                fit_stats(emb).save(path)
                return {"gap_stats": str(path), "fitted_on": [str(source)], "visual_goals": emb.visual.shape[0],
                        "texts": emb.text.shape[0]}

            once(marker_of(path), work)
            return path
        encoder_dir = self.encoder_dir(kind)

        def fit_on_corpus() -> dict:
            encoder = self._encoder(encoder_dir)
            corpus = self.encoder_corpus(kind)
            sets = [embed_dataset(encoder, f) for f in corpus]
            GapStats.fit(torch.cat([e.visual for e in sets]), torch.cat([e.text for e in sets]),
                         encoder=encoder.identity).save(path)
            return {"gap_stats": str(path), "fitted_on": [str(f) for f in corpus],
                    "visual_goals": sum(e.visual.shape[0] for e in sets), "texts": sum(e.text.shape[0] for e in sets)}

        once(marker_of(path), fit_on_corpus)
        return path

    def embeddings(self, suite: str, kind: str) -> Path:
        path = self.root / embeddings_file(suite, kind)
        if kind == "captioned":
            return self._captions(suite, path)
        demos = self.data(suite).demos
        encoder_dir = self.encoder_dir(kind)

        def work() -> dict:
            embed_dataset(self._encoder(encoder_dir), demos).save(path)
            return {"embeddings": str(path)}

        once(marker_of(path), work)
        return path

    def _captions(self, suite: str, path: Path) -> Path:
        broad = self.embeddings(suite, "broad")
        encoder_dir = self.encoder_dir("broad")

        def work() -> dict:
            encoder = self._encoder(encoder_dir)
            emb = EmbeddingSet.load(broad)
            accuracy: dict = {}
            if self.grid.captions.captioner == "openai":
                captions = self._vlm_captions(suite)
                vocabulary = None
            else:
                vocabulary = caption_vocabulary(suite)
                captions = retrieval_captions(emb, encoder, list(vocabulary))
                accuracy = caption_accuracy(emb, captions, vocabulary)
            captioned_embeddings(emb, captions, encoder).save(path)
            banned = excluded_texts(suite)
            true_hits = sum(normalize_instruction(c) in banned for c in captions)
            per_demo = dict(zip(emb.visual_episode, captions, strict=True))
            return {"embeddings": str(path), "captioner": self.grid.captions.captioner, **accuracy,
                    "captions": per_demo, "vocabulary": vocabulary,
                    "captions_equal_to_a_suite_instruction": true_hits}

        once(marker_of(path), work)
        return path

    def _vlm_captions(self, suite: str) -> list[str]:
        from robomutual.data.episodes import FrameReader, index_episodes

        c = self.grid.captions
        captioner = OpenAICaptioner(c.base_url, c.model, c.api_key_env)
        reader, out = FrameReader(), []
        for ref in index_episodes(self.data(suite).demos):  # the same order embed_dataset uses
            first, last = reader.read(ref, [0, ref.length - 1])
            out.append(captioner.caption(first, last))
        reader.close()
        return out

    # --- cells ----------------------------------------------------------------------------------------
    def compute_shared_stages(self, cells: list[Cell]) -> None:
        """Every shared stage ``cells`` need, computed here unless its marker says it is done (a stage job's work)."""
        for cell in cells:
            self.trained_policy(cell, shared_only=True)

    def missing_stages(self, cells: list[Cell]) -> list[Stage]:
        """The shared stages ``cells`` need whose marker is not written yet (the plan's stages are the ones
        compute_shared_stages computes)."""
        return [s for s in plan_grid(self.grid, cells).stages if not (self.root / s.marker).is_file()]

    def policy_encoder_dir(self, cell: Cell) -> Path:
        """The encoder the cell's policy embeds prompts with (synthetic captions: the broad encoder's)."""
        return self.encoder_dir(self.grid.methods[cell.method].encoder_kind)

    def embedding_kind(self, cell: Cell) -> str:
        """The embedding cache (and statistics) the cell's policy trains on: its encoder's, or the captions'."""
        return self.grid.methods[cell.method].embedding_kind

    def trained_policy(self, cell: Cell, shared_only: bool = False) -> Path | None:
        """The cell's trained policy (trained now unless its marker says it is done); with ``shared_only``,
        only the shared stages it needs, computed or found (what a launcher computes before dispatching)."""
        g = self.grid
        out = self.training_dir(cell) / "train"
        kind = self.embedding_kind(cell)
        embeddings = self.embeddings(cell.suite, kind)
        encoder_dir = self.policy_encoder_dir(cell)
        gap_stats = self.gap_stats(cell.suite, kind)
        dataset = self.data(cell.suite).demos
        if shared_only:
            return None

        def work() -> dict:
            policy = cell_policy_config(g, cell)
            resume = str(out) if (out / "checkpoints" / "last").exists() else None
            steps = g.policy.steps_for(cell.train)
            warmup = g.policy.warmup_steps if g.policy.warmup_steps is not None else min(500, steps // 10)
            train(TrainConfig(dataset=str(dataset), embeddings=str(embeddings), encoder_dir=str(encoder_dir),
                              gap_stats=str(gap_stats), early_frames=g.policy.early_frames,
                              early_fraction=g.policy.early_fraction, ema=g.policy.ema, ema_power=g.policy.ema_power,
                              policy=policy, steps=steps, batch_size=g.policy.batch_size, warmup_steps=warmup,
                              save_every=max(1, steps // 4), output_dir=out, threads=self.threads, seed=cell.seed,
                              resume=resume, progress=self.show_progress, name=cell.training_id))
            return {"checkpoint": str(out / "checkpoints" / "last")}

        once(self.training_dir(cell) / TRAIN_DONE, work)
        prune_checkpoints(out / "checkpoints")
        return out / "checkpoints" / "last"

    def digest(self, path: Path) -> str:
        """Content digest of a finished stage's file or folder (``archive.content_digest``), once per process."""
        key = str(Path(path).resolve())
        if key not in self._digests:
            self._digests[key] = content_digest(path)
        return self._digests[key]

    def shared_input_digests(self, cell: Cell) -> dict[str, str]:
        """Digests of the shared stages a cell is computed from (what an imported cell must have been, too)."""
        kind = self.embedding_kind(cell)
        data = self.data(cell.suite)
        paths = {"demos": data.demos, "prompt_demos": data.prompts,
                 "encoder": self.policy_encoder_dir(cell),
                 "embeddings": self.embeddings(cell.suite, kind), "gap_stats": self.gap_stats(cell.suite, kind)}
        return {name: self.digest(path) for name, path in paths.items()}

    def sibling_cells(self, cell: Cell) -> list[Path]:
        """The folders of the finished cells of the cell's training (itself included, if finished)."""
        trainings = self.cell_dir(cell).parent.parent  # <suite>/<method>/train-<modality>, as Cell.id lays out
        return sorted(p.parent for p in trainings.glob(f"eval-*/seed-{cell.seed}/{RESULT}"))

    def check_policy_of_siblings(self, cell: Cell, policy_digest: str) -> None:
        """Refuse to evaluate a policy unlike the one its finished sibling cells (same training, another eval
        modality) were evaluated with: a policy retrained after an import must reproduce the archived one."""
        for sibling in self.sibling_cells(cell):
            recorded = read_result(sibling).get("inputs", {}).get("policy")
            if recorded is not None and recorded != policy_digest:
                raise InputError(
                    f"the policy of {cell.training_id} here ({policy_digest[:12]}) is not the one "
                    f"{sibling} was evaluated with ({recorded[:12]}): this machine's training does not "
                    "reproduce the imported cells' (another machine or library version). Run the grid into another "
                    "--output_dir without --import_results, or remove this training's cells to redo them here")

    @staticmethod
    def deleted_dims(checkpoint: Path) -> int:
        """How many dimensions the trained policy deletes (0 without `delete`): its own saved reducer's k."""
        from robomutual.gap.reducer import GapReducer

        return GapReducer.load(checkpoint).delete_k

    def run_cell(self, cell: Cell) -> dict:
        g = self.grid
        marker = self.cell_dir(cell) / RESULT
        if marker.is_file():
            if self.finished(cell):
                return read_result(self.cell_dir(cell))
            kept = self.trained(cell)
            print(f"[experiment] {cell.id}: evaluated again with {self.episodes_per_task(cell)} episodes per task "
                  f"(it has {self.recorded_episodes(cell)}); " + ("its trained policy is kept" if kept else
                  "its policy is trained here first (an imported cell carries none: on another CPU model the "
                  "retrained policy differs and its archived siblings refuse it)"), flush=True)
            marker.unlink()
        start = time.perf_counter()
        checkpoint = self.trained_policy(cell)
        train_seconds = json.loads((self.training_dir(cell) / TRAIN_DONE).read_text())["seconds"]
        data = self.data(cell.suite)
        inputs = {**self.shared_input_digests(cell), "policy": self.digest(checkpoint)}
        self.check_policy_of_siblings(cell, inputs["policy"])
        eval_info = self.cell_dir(cell) / EVAL_INFO
        eval_dir = eval_info.parent
        if eval_dir.exists():  # a half-finished evaluation of a killed run: redo it whole
            shutil.rmtree(eval_dir)
        t = time.perf_counter()
        # the encoder of this grid folder, not the path the checkpoint recorded (an imported policy's names the
        # folder it was trained in; the policy refuses an encoder of another identity)
        evaluate(cell_eval_config(g, cell, policy=str(checkpoint), prompt_dataset=str(data.prompts),
                                  encoder_dir=str(self.policy_encoder_dir(cell)), videos_per_task=0, output_dir=eval_dir,
                                  threads=self.threads))
        info = json.loads(eval_info.read_text())
        agg = info["aggregated"]
        protocol = "success_any" if g.eval.success == "any" else "success_last"
        per_task = {k: v[protocol]["pc_success"] for k, v in info["per_task"].items()}
        result = {**asdict(cell), "id": cell.id, "episodes_per_task": self.episodes_per_task(cell),
                  "pc_success": float(np.mean(list(per_task.values()))),
                  "protocol": protocol,
                  "success_any": agg["success_any"], "success_last": agg.get("success_last"),
                  "per_task": per_task,
                  "method": cell.method, "method_spec": g.methods[cell.method].to_dict(),
                  "delete_k_used": self.deleted_dims(checkpoint),
                  "train_seconds": train_seconds, "eval_seconds": time.perf_counter() - t,
                  "cell_seconds": time.perf_counter() - start, "checkpoint": str(checkpoint),
                  "eval_info": str(eval_info), "inputs": inputs,
                  "environment": environment(self.threads or 0),
                  "command": reproduce_command(g, cell)}
        write_json(marker, result)
        return result

    def run(self, cells: list[Cell], launcher: Dispatcher | None = None,
            on_result: Callable[[dict], None] | None = None) -> list[dict]:
        """Every cell's result (with a detached launcher, of the cells finished before). The shared stages the cells
        to run need are computed first: here, without a launcher or with the local one, else as the launcher's stage
        job that the groups' jobs wait on. Then the cells run here one after another, or, with a launcher, each
        training group (the cells of one policy) as one task on a worker. ``on_result`` is called with each cell
        finished now."""
        from tqdm import tqdm

        done = [c for c in cells if self.finished(c)]
        todo = [c for c in cells if c not in done]
        print(f"[experiment {self.grid.name}] {len(cells)} cells: {len(done)} finished, {len(todo)} to run "
              f"-> {self.root}", flush=True)
        results = [self.run_cell(c) for c in done]
        # cells of one training run next to each other, so its policy is trained once, then evaluated
        todo.sort(key=lambda c: (c.training_id, c.eval))
        # once, before any group runs: no two workers ever compute a shared stage
        if launcher is None:
            self.compute_shared_stages(todo)
        elif todo:
            launcher.prepare_stages(todo, self.missing_stages(todo))
        bar = tqdm(total=len(cells), initial=len(done), unit="cell", desc=f"grid {self.grid.name}",
                   disable=not self.show_progress)

        def finished(result: dict) -> None:
            results.append(result)
            bar.update(1)
            print(f"[experiment] {result['id']}: {result['pc_success']:.1f}% ({result['cell_seconds']:.0f} s)",
                  flush=True)
            if on_result is not None:
                on_result(result)

        try:
            if launcher is None:
                for cell in todo:
                    bar.set_postfix_str(cell.id)
                    finished(self.run_cell(cell))
            else:
                groups: dict[str, list[Cell]] = {}
                for cell in todo:
                    groups.setdefault(cell.training_id, []).append(cell)
                launcher.dispatch(list(groups.values()), finished)
        finally:
            bar.close()
        return results


def prune_checkpoints(folder: Path) -> None:
    """Keep only the checkpoint ``last`` points to: a grid trains dozens of policies, and each intermediate
    checkpoint (weights + optimizer state, ~0.5 GB for the cpu profile) is only needed until the run finishes."""
    last = folder / "last"
    if not last.exists():
        return
    keep = last.resolve().name
    for entry in folder.iterdir():
        if entry.is_dir() and not entry.is_symlink() and entry.name != keep:
            shutil.rmtree(entry)


def reproduce_command(grid: Grid, cell: Cell) -> str:
    source = grid.source if grid.source is not None else "<grid file>"
    return f"robomutual experiment {source} --only='{cell.id}'"


