"""``robomutual <verb> [--flag=value ...]``: one entry point, one dataclass config per verb.

Flags are parsed by draccus (the parser LeRobot uses), so nested fields take dotted flags such as
``--gap.collapse=delete --gap.delete_k=40`` and ``--config_path=file.yaml`` loads a saved config.
A bare boolean flag means true: ``--tiny`` is ``--tiny=true`` (draccus alone would ask for a value).
``robomutual <verb> --help`` lists every flag of a verb with its default.
"""

from __future__ import annotations

import dataclasses
import re
import sys
import types
import typing
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import yaml
from draccus.argparsing import ArgumentParser
from draccus.help_formatter import SimpleHelpFormatter
from draccus.utils import ParsingError

from robomutual.errors import RobomutualError


class _HelpFormatter(SimpleHelpFormatter):
    """draccus's help formatter, with a literal '%' in a field's comment escaped: argparse %-formats every help
    string, so "37% top-1" in a comment made `--help` crash (ValueError: unsupported format character)."""

    def _get_help_string(self, action) -> str:
        return re.sub(r"%(?!\(\w+\)s)", "%%", super()._get_help_string(action) or "")


@dataclass(frozen=True)
class Verb:
    config_class: type
    run: Callable[[object], object]
    summary: str
    # the flag a leading positional argument fills (`robomutual experiment grid.toml`)
    positional: str | None = None


def _verbs() -> dict[str, Verb]:
    # Imported here so that `robomutual --help` stays fast and a verb's heavy imports load only when used.
    from robomutual import quickstart
    from robomutual.embed import EmbedConfig, embed
    from robomutual.envs import cli as envs_cli
    from robomutual.eval.run import EvalConfig, evaluate
    from robomutual.experiments.archive import ArchiveConfig, archive
    from robomutual.experiments.config import ExperimentConfig
    from robomutual.experiments.experiment import run_experiment
    from robomutual.experiments.report import ReportConfig, report
    from robomutual.gap import cli as gap_cli
    from robomutual.policy.bank_rebuild import GoalBankConfig, goal_bank_command
    from robomutual.policy.train import TrainConfig, train
    from robomutual.pretrain.train import PretrainConfig, pretrain
    from robomutual.serving.cli import ServeConfig, serve

    return {
        "quickstart": Verb(quickstart.QuickstartConfig, quickstart.quickstart,
                           "the whole pipeline that exists, end to end, on the built-in benchmark"),
        "demos": Verb(envs_cli.DemosConfig, envs_cli.demos, "scripted-expert demos of a built-in suite as HDF5 files"),
        "pretrain": Verb(PretrainConfig, pretrain, "DecisionNCE pretraining of the visual tower (torchrun for DDP)"),
        "embed": Verb(EmbedConfig, embed, "embedding cache: visual goal of every demo, every instruction and paraphrase"),
        "train": Verb(TrainConfig, train, "the diffusion policy on cached goal embeddings of one prompt modality"),
        "goal-bank": Verb(GoalBankConfig, goal_bank_command, "write the goal bank (prompt projection) of a "
                          "checkpoint saved before banks were kept"),
        "eval": Verb(EvalConfig, evaluate, "rollouts of a policy prompted with text or visual goals, with controls"),
        "experiment": Verb(ExperimentConfig, run_experiment,
                           "train and evaluate every cell of a grid file (the paper's figures); re-run to resume",
                           positional="grid"),
        "report": Verb(ReportConfig, report, "markdown + figures of a grid folder's finished cells",
                       positional="grid_dir"),
        "archive": Verb(ArchiveConfig, archive, "a grid folder's finished cells and report as a small folder to keep "
                        "(--import_results resumes the grid from it elsewhere)", positional="grid_dir"),
        "serve": Verb(ServeConfig, serve, "a trained policy behind a WebSocket on openpi's protocol, for robots"),
        "gap fit": Verb(gap_cli.GapFitConfig, gap_cli.gap_fit, "fit per-modality gap statistics on an embedding file"),
        "gap report": Verb(gap_cli.GapReportConfig, gap_cli.gap_report,
                           "retrieval, cosine statistics, heatmaps and t-SNE of an embedding file"),
    }


def _usage(verbs: dict[str, Verb]) -> str:
    width = max(len(v) for v in verbs)
    lines = ["usage: robomutual <verb> [--flag=value ...]   (robomutual <verb> --help for its flags)", "", "verbs:"]
    lines += [f"  {name.ljust(width)}  {verb.summary}" for name, verb in verbs.items()]
    return "\n".join(lines)


def _unwrap_optional(typ: object) -> object:
    """``X | None`` -> ``X``; any other type unchanged."""
    if typing.get_origin(typ) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return typ


def bool_flags(config_class: type, prefix: str = "") -> set[str]:
    """Dotted names of every ``bool`` (or ``bool | None``) field of a config dataclass, nested ones included."""
    # get_type_hints resolves the string annotations that `from __future__ import annotations` leaves
    hints = typing.get_type_hints(config_class)
    names: set[str] = set()
    for f in dataclasses.fields(config_class):
        typ = _unwrap_optional(hints[f.name])
        if typ is bool:
            names.add(prefix + f.name)
        elif dataclasses.is_dataclass(typ) and isinstance(typ, type):
            names |= bool_flags(typ, f"{prefix}{f.name}.")
    return names


def expand_bare_bools(args: Sequence[str], config_class: type) -> list[str]:
    """``--flag`` -> ``--flag=true`` for the config's bool fields; every other argument unchanged.

    A flag followed by a value (``--flag false``) keeps that value: only a flag at the end or followed by
    another flag is bare.
    """
    flags = bool_flags(config_class)
    out = []
    for i, arg in enumerate(args):
        bare = arg.startswith("--") and "=" not in arg and arg[2:] in flags
        followed_by_value = i + 1 < len(args) and not args[i + 1].startswith("-")
        out.append(f"{arg}=true" if bare and not followed_by_value else arg)
    return out


def _our_cause(exc: BaseException) -> RobomutualError | None:
    """The first of the project's errors in ``exc``'s chain of explicit causes (``raise ... from``), if any: not the
    implicit context, which may hold an error already handled."""
    while exc is not None:
        if isinstance(exc, RobomutualError):
            return exc
        exc = exc.__cause__
    return None


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verbs = _verbs()
    # the longest run of leading words that names a verb ("gap fit" before "gap")
    for n in (2, 1):
        name = " ".join(argv[:n])
        if len(argv) >= n and name in verbs:
            verb, rest = verbs[name], argv[n:]
            break
    else:
        if not argv or argv[0] in ("-h", "--help", "help"):
            print(_usage(verbs))
            return 0
        print(f"robomutual: unknown verb {' '.join(argv[:2])!r}\n\n{_usage(verbs)}", file=sys.stderr)
        return 2
    if verb.positional and rest and not rest[0].startswith("-"):
        rest = [f"--{verb.positional}={rest[0]}", *rest[1:]]
    rest = expand_bare_bools(rest, verb.config_class)
    try:
        cfg = ArgumentParser(verb.config_class, formatter_class=_HelpFormatter, prog=f"robomutual {name}").parse_args(rest)
    except ParsingError as exc:
        # a nested config's own check (PolicyConfig's head, EncoderConfig's tower) reaches draccus as the cause of
        # "Couldn't instantiate class ...": show that check's message, not a traceback
        cause = _our_cause(exc)
        if cause is None:
            raise
        print(f"robomutual {name}: error: {cause}", file=sys.stderr)
        return 2
    except yaml.YAMLError as exc:
        # draccus reads every flag's value as YAML, where a leading * is an alias (--only=*seed-0)
        problem = " ".join(str(exc).split())
        print(f"robomutual {name}: error: a flag's value is not valid YAML ({problem}); quote a value that starts "
              "with * & ! [ or {, as in --only='\"*seed-0\"'", file=sys.stderr)
        return 2
    try:
        verb.run(cfg)
    except (RobomutualError, FileNotFoundError) as exc:
        print(f"robomutual {name}: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
