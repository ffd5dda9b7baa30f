"""The command line: a bare boolean flag means true, at any nesting depth; explicit values still work."""

from __future__ import annotations

from dataclasses import dataclass, field

import draccus
import pytest

from robomutual import cli
from robomutual.cli import bool_flags, expand_bare_bools, main
from robomutual.eval.run import EvalConfig
from robomutual.quickstart import QuickstartConfig


@dataclass
class Inner:
    fast: bool = False
    width: int = 4


@dataclass
class Outer:
    tiny: bool = False
    maybe: bool | None = None
    name: str = "x"
    inner: Inner = field(default_factory=Inner)
    optional_inner: Inner | None = None


def _parse(args: list[str]) -> Outer:
    return draccus.parse(Outer, args=expand_bare_bools(args, Outer))


def test_bool_flags_finds_nested_and_optional_bools_only():
    assert bool_flags(Outer) == {"tiny", "maybe", "inner.fast", "optional_inner.fast"}


def test_bare_flags_mean_true_and_explicit_values_are_kept():
    cfg = _parse(["--tiny", "--maybe", "--inner.fast"])
    assert cfg.tiny is True and cfg.maybe is True and cfg.inner.fast is True
    cfg = _parse(["--tiny=false", "--inner.fast=true", "--maybe=false"])
    assert cfg.tiny is False and cfg.inner.fast is True and cfg.maybe is False
    # a value given as the next argument stays that flag's value
    assert _parse(["--tiny", "false", "--name=y"]).tiny is False
    # a bare flag before another flag, and a non-bool flag is never touched
    assert expand_bare_bools(["--tiny", "--name", "z"], Outer) == ["--tiny=true", "--name", "z"]


def test_bare_non_bool_flag_still_fails_in_draccus():
    with pytest.raises(SystemExit):
        _parse(["--name"])


def test_real_verb_configs_accept_bare_flags():
    assert draccus.parse(EvalConfig, args=expand_bare_bools(["--early_stop"], EvalConfig)).early_stop is True
    cfg = draccus.parse(QuickstartConfig, args=expand_bare_bools(["--policy.bf16", "--tiny=false"], QuickstartConfig))
    assert cfg.policy.bf16 is True and cfg.tiny is False


def test_main_parses_a_bare_flag(monkeypatch):
    import robomutual.eval.run as eval_run

    seen = []
    monkeypatch.setattr(eval_run, "evaluate", seen.append)  # the verb table imports it at call time
    assert main(["eval", "--early_stop", "--episodes=3"]) == 0
    assert seen[0].early_stop is True and seen[0].episodes == 3


@pytest.mark.parametrize("verb", sorted(cli._verbs()))
def test_every_verb_prints_its_help(verb, capsys):
    """`--help` of every verb and sub-verb prints the flags and exits 0 (a '%' in a field's comment made argparse's
    %-formatting crash `quickstart --help`)."""
    with pytest.raises(SystemExit) as exc:
        cli.main([*verb.split(), "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: robomutual {verb}"), out[:200]
    assert "options:" in out and "(default:" in out
