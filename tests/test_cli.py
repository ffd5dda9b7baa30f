"""The command line: a bare boolean flag means true, at any nesting depth; explicit values still work."""

from __future__ import annotations

from dataclasses import dataclass, field

import draccus
import pytest

from robomutual import cli
from robomutual.cli import bool_flags, expand_bare_bools, main
from robomutual.eval.run import EvalConfig
from robomutual.presets import explicit_fields, preset_field, records_explicit_fields
from robomutual.pretrain.train import PRETRAIN_IMAGE_SIZE, PretrainConfig
from robomutual.quickstart import QuickstartConfig
from robomutual.runs import RunConfig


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


@records_explicit_fields
@dataclass
class Tower:
    kind: str = "plain"
    size: int = 96


def _small_tower(**given: object) -> Tower:
    return Tower(**{"size": 64, **given})


@dataclass
class WithPreset(RunConfig):
    tower: Tower = preset_field(_small_tower)
    plain: Tower = field(default_factory=lambda: Tower(size=32))


def test_flags_of_a_preset_field_go_on_top_of_its_default_not_its_class_default():
    """draccus builds a nested dataclass from its flags alone: `--tower.kind=wide` would give Tower(kind='wide') at
    the class's 96; a preset field keeps the factory's 64 (and a field without the marker shows draccus's own
    behaviour, so the test would fail if the rebuild did nothing)."""
    cfg = draccus.parse(WithPreset, args=["--tower.kind=wide", "--plain.kind=wide"])
    assert (cfg.tower.kind, cfg.tower.size) == ("wide", 64)
    assert (cfg.plain.kind, cfg.plain.size) == ("wide", 96)  # no marker: the class default
    assert draccus.parse(WithPreset, args=["--tower.size=128"]).tower.size == 128  # an explicit flag wins
    untouched = draccus.parse(WithPreset, args=[])
    assert untouched.tower == _small_tower() and explicit_fields(untouched.tower) == {"size"}  # idempotent
    mutated = Tower(kind="wide")
    mutated.size = 128  # set after construction: kept, as a flag would be
    assert WithPreset(tower=mutated).tower == Tower(kind="wide", size=128)
    assert WithPreset(tower=Tower(kind="wide")).tower == Tower(kind="wide", size=64)


def test_verb_encoders_keep_their_64_px_under_other_encoder_flags():
    for config_class in (PretrainConfig, QuickstartConfig):
        cfg = draccus.parse(config_class, args=["--encoder.visual=resnet34"])
        assert (cfg.encoder.visual, cfg.encoder.image_size) == ("resnet34", PRETRAIN_IMAGE_SIZE)
        assert draccus.parse(config_class, args=["--encoder.image_size=96"]).encoder.image_size == 96


def test_a_nested_configs_refusal_is_printed_not_raised(capsys):
    assert main(["quickstart", "--policy.head=nope"]) == 2
    err = capsys.readouterr().err
    assert "head='nope' is not one of" in err and "Traceback" not in err


def test_a_flag_value_yaml_cannot_read_names_the_fix(capsys):
    assert main(["eval", "--name=*star"]) == 2
    err = capsys.readouterr().err
    assert "not valid YAML" in err and "quote" in err
