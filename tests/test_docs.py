"""The docs: the CLI reference is what the configs give, every flag has a help line, the site builds strictly."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from robomutual import cli_reference

ROOT = Path(__file__).resolve().parents[1]


def test_cli_reference_is_current():
    """docs/cli.md equals what the verbs' configs render now: a flag added, renamed or re-documented without
    regenerating the page fails here."""
    assert (ROOT / "docs" / "cli.md").read_text() == cli_reference.render(), \
        "docs/cli.md is stale: run `python -m robomutual.cli_reference`"


def test_check_mode_detects_a_stale_reference(tmp_path):
    out = tmp_path / "cli.md"
    assert cli_reference.main(["--out", str(out)]) == 0
    assert cli_reference.main(["--check", "--out", str(out)]) == 0
    out.write_text(out.read_text().replace("| `--seed` |", "| `--sead` |", 1))
    assert cli_reference.main(["--check", "--out", str(out)]) == 1


def test_every_flag_has_a_help_line():
    assert cli_reference.undocumented_flags() == {}


def test_reference_lists_every_flag_of_every_verb():
    """Each flag argparse knows for a verb appears in that verb's section (none dropped by the renderer)."""
    text = cli_reference.render()
    for name, verb in cli_reference.cli._verbs().items():
        section = text.split(f"## robomutual {name}\n", 1)[1].split("\n## ", 1)[0]
        _, actions = cli_reference._options(verb.config_class, name)
        for action in actions:
            assert f"| `{action.option_strings[0]}` |" in section, (name, action.option_strings[0])


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None, reason="the `docs` extra (mkdocs-material) is not installed")
def test_docs_site_builds_strictly(tmp_path):
    """`mkdocs build --strict`: a broken link or anchor, or a page left out of the nav, fails the build."""
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    run = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                         cwd=ROOT, capture_output=True, text=True, env=env, timeout=300)
    assert run.returncode == 0, run.stdout + run.stderr
    assert (tmp_path / "site" / "cli" / "index.html").exists()


def test_the_readme_is_a_front_page():
    """At most about 200 lines, none over 400 characters, and the two set-up commands CI relies on."""
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 200
    assert [i + 1 for i, line in enumerate(lines) if len(line) > 400] == []
    assert any(line.startswith("make quickstart") for line in lines) and any(line.startswith("make test") for line in lines)


def _sections(text: str) -> list[tuple[str, list[str]]]:
    """(heading, lines) of each section of a Markdown file (## and ### headings)."""
    out: list[tuple[str, list[str]]] = [("", [])]
    for line in text.splitlines():
        if line.startswith("## ") or line.startswith("### "):
            out.append((line, []))
        else:
            out[-1][1].append(line)
    return out


def test_every_measured_number_in_the_readmes_tables_has_its_command():
    """A README table row that reports a measurement (a percentage, a decimal, a time) names the command that
    produced it: in a code span (`make ...`, `python ...`, `robomutual ...`) in the text between the previous
    table or heading and its table, in the row itself, or by a link in the row to the docs page whose table has
    the command (docs/results.md, docs/ladder.md)."""
    import re

    measured = re.compile(r"\d+(\.\d+)?\s?%|\b\d+\.\d+\b|\b\d+(\.\d+)? (ms|min|s)\b")
    command = re.compile(r"`(make|python|robomutual) [^`]+`")
    linked = re.compile(r"\]\((docs/)?(results|ladder)\.md[^)]*\)")
    missing, prose, in_table = [], [], False
    for line in (ROOT / "README.md").read_text().splitlines():
        is_row = line.startswith("|")
        if line.startswith("#") or (in_table and not is_row):  # a heading or a table's end starts new prose
            prose = []
        in_table = is_row
        if not is_row:
            prose.append(line)
        elif not line.startswith("|---") and measured.search(line):
            if not (command.search("\n".join(prose)) or command.search(line) or linked.search(line)):
                missing.append(line[:100])
    assert missing == [], "README table rows with numbers but no command before their table, in the row, or a link"


def test_no_changelog_entry_is_listed_twice():
    """Each entry (a bullet with its continuation lines) of CHANGELOG.md appears once: a merge or a copy that
    repeats one fails here."""
    entries: list[str] = []
    for line in (ROOT / "CHANGELOG.md").read_text().splitlines():
        if line.startswith("- "):
            entries.append(line)
        elif line.startswith("  ") and entries:
            entries[-1] += "\n" + line
    repeated = sorted({entry.splitlines()[0][:80] for entry in entries if entries.count(entry) > 1})
    assert repeated == [], f"CHANGELOG.md lists these entries more than once: {repeated}"
