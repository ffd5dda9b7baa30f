"""The CLI reference (docs/cli.md), generated from the verbs' configs: every flag with its type, default and help.

    python -m robomutual.cli_reference           # rewrite docs/cli.md
    python -m robomutual.cli_reference --check   # exit 1 when docs/cli.md is not what the configs give (a test runs it)

The flags, types, defaults and descriptions are read from the same argparse parsers `robomutual <verb> --help`
prints (draccus builds them from each verb's dataclass and the comment above each field), so the reference
cannot disagree with `--help`; the policy profiles' table is read from ``PROFILES``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from draccus.argparsing import ArgumentParser

from robomutual import cli

DEFAULT_OUT = Path("docs/cli.md")  # run from the repository's root
HEADER = """# CLI reference

Every verb of `robomutual <verb>` and every flag it takes, generated from the verbs' configs by
`python -m robomutual.cli_reference` (a test fails when this page is stale). Flags take `--flag=value`; nested
fields take dotted flags (`--policy.gap.collapse=delete`); a bare boolean flag means true (`--tiny`);
`--config_path=file.yaml` reads fields from a YAML or JSON file of the config's fields. `robomutual <verb> --help`
prints the same flags; its defaults of nested fields (`--policy.*`, `--encoder.*`) are the nested class's own,
where this page shows what the verb really uses (its profile and factory defaults applied).
"""


def _cell(text: object) -> str:
    """One markdown table cell: one line, pipes escaped."""
    return " ".join(str(text).split()).replace("|", "\\|")


def _options(config_class: type, prog: str) -> tuple[argparse.ArgumentParser, list[argparse.Action]]:
    parser = ArgumentParser(config_class, formatter_class=cli._HelpFormatter, prog=prog).parser
    return parser, [a for a in parser._actions if a.option_strings and a.dest not in ("help", "config_path")]


def undocumented_flags() -> dict[str, list[str]]:
    """Verb -> its flags whose help is empty (a test asserts there are none)."""
    out = {}
    for name, verb in cli._verbs().items():
        _, actions = _options(verb.config_class, f"robomutual {name}")
        missing = [a.option_strings[0] for a in actions if not (a.help or "").strip()]
        if missing:
            out[name] = missing
    return out


def _nested_default(config: object, dotted: str) -> object:
    """The value a default-constructed verb config holds at ``dotted`` (its nested factories and profiles applied)."""
    value = config
    for part in dotted.split("."):
        value = getattr(value, part)
    return value


def _default(config: object, action: argparse.Action) -> str:
    name = action.option_strings[0][2:]
    if "." not in name:  # top-level: argparse's own (never read through an instance: ServeConfig reads the environment)
        value = action.default
    else:
        value = _nested_default(config, name)
        if name.endswith("policy.bf16"):  # the cpu profiles follow the machine (runtime.native_bf16)
            return "`<native bf16>`"
    if value in (None, argparse.SUPPRESS):
        return ""
    return f"`{list(value) if isinstance(value, tuple) else value}`"


def _verb_section(name: str, verb: cli.Verb) -> list[str]:
    parser, actions = _options(verb.config_class, f"robomutual {name}")
    formatter = parser._get_formatter()
    config = verb.config_class()
    lines = [f"## robomutual {name}", "", verb.summary[0].upper() + verb.summary[1:] + "."]
    if verb.positional:
        lines += ["", f"A first argument without `--` fills `--{verb.positional}`."]
    lines += ["", "| flag | type | default | description |", "|---|---|---|---|"]
    for action in actions:
        metavar = formatter._format_args(action, formatter._get_default_metavar_for_optional(action))
        lines.append(f"| `{action.option_strings[0]}` | {_cell(metavar)} | {_cell(_default(config, action))} | "
                     f"{_cell(action.help)} |")
    return [*lines, ""]


def _profiles_section() -> list[str]:
    from robomutual.policy.configuration import PROFILES

    lines = ["## Policy profiles (`--policy.profile`)", "",
             "A named profile sets the fields it lists unless the flag is given; the `--policy.*` defaults in the "
             "tables above are the default profile's (`cpu`). `custom` sets nothing.", "",
             "| profile | fields it sets |", "|---|---|"]
    for name, values in PROFILES.items():
        if not values:
            continue
        # the cpu profiles' bf16 follows the machine (runtime.native_bf16): say so instead of this machine's answer
        shown = ", ".join(f"`{k}={'<native bf16>' if k == 'bf16' else v}`" for k, v in values.items())
        lines.append(f"| `{name}` | {_cell(shown)} |")
    return [*lines, ""]


def render() -> str:
    lines = [HEADER]
    for name, verb in cli._verbs().items():
        lines += _verb_section(name, verb)
    lines += _profiles_section()
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="write (or --check) the CLI reference")
    p.add_argument("--check", action="store_true", help="exit 1 if the file differs from what the configs give")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = p.parse_args(argv)
    text = render()
    if args.check:
        current = args.out.read_text() if args.out.exists() else ""
        if current != text:
            print(f"{args.out} is stale: run `python -m robomutual.cli_reference`", file=sys.stderr)
            return 1
        return 0
    args.out.write_text(text)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
