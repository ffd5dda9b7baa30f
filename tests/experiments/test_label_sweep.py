"""The labelled-fraction section of a grid report: which fraction's text prompts reach 0.9 x the fully labelled
policy's, gated by the blind control, and whether visual prompts stay comparable with the visual-only policy's."""

from __future__ import annotations

import numpy as np
import pytest

from robomutual.errors import InputError
from robomutual.experiments.claim_data import Episodes
from robomutual.experiments.claim_stats import FAILS, HOLDS, UNCLEAR
from robomutual.experiments.claims import condition_intervals
from robomutual.experiments.grid import labelled_fraction
from robomutual.experiments.label_sweep import (
    TEXT_SHARE,
    pct,
    section,
    smallest_fraction,
    text_claims,
    visual_claims,
)

N, TASKS = 50, 8  # episodes per task and tasks: the binomial floor is about 1.6 points on a - 0.9 b


def _episodes(rates: list[float]) -> Episodes:
    """One condition with each seed's rate on every task (multiples of 1/N)."""
    r = np.repeat(np.asarray(rates, dtype=float)[:, None], TASKS, axis=1)
    return Episodes([0, 1, 2], [f"t{i}" for i in range(TASKS)], np.full(r.shape, float(N)), np.round(r * N))


def _grid(blind_at_30: float = 0.10) -> dict:
    text_full = [0.80, 0.82, 0.78]
    per_train = {  # train -> eval -> per-seed rates
        "visual": {"text": [0.30] * 3, "visual": [0.70] * 3, "blind": [0.10] * 3},
        "labelled:0.1": {"text": [0.40] * 3, "visual": [0.70] * 3, "blind": [0.10] * 3},
        "labelled:0.3": {"text": text_full, "visual": [0.72, 0.70, 0.68], "blind": [blind_at_30] * 3},
        "text": {"text": text_full, "visual": [0.40] * 3, "blind": [0.10] * 3},
    }
    return {("s", "m", train, ev): _episodes(rates) for train, evs in per_train.items() for ev, rates in evs.items()}


def test_fractions_of_train_names():
    assert [labelled_fraction(t) for t in ("visual", "labelled:0.02", "text")] == [0.0, 0.02, 1.0]
    with pytest.raises(InputError):
        labelled_fraction("both")
    assert [pct(f) for f in (0.0, 0.001, 0.02, 0.025, 1.0)] == ["0%", "0.1%", "2%", "2.5%", "100%"]


def test_text_claim_is_the_ratio_against_the_fully_labelled_policy_and_the_answer_its_smallest_fraction():
    episodes = _grid()
    trains = {0.0: "visual", 0.1: "labelled:0.1", 0.3: "labelled:0.3", 1.0: "text"}
    rows = {r["fraction"]: r for r in text_claims(episodes, "s", "m", trains)}
    assert sorted(rows) == [0.0, 0.1, 0.3]
    # the statistic is a - 0.9 b in points, from the two conditions' success alone
    for fraction, train in trains.items():
        if fraction < 1:
            expected = episodes[("s", "m", train, "text")].pc_success - TEXT_SHARE * episodes[("s", "m", "text", "text")].pc_success
            assert rows[fraction]["statistic"] == pytest.approx(expected)
    assert [rows[f]["verdict"] for f in (0.0, 0.1, 0.3)] == [FAILS, FAILS, HOLDS]
    assert smallest_fraction(list(rows.values())) == 0.3
    visual = {r["fraction"]: r["verdict"] for r in visual_claims(episodes, "s", "m", trains)}
    assert visual == {0.1: HOLDS, 0.3: HOLDS, 1.0: FAILS}  # the text-only policy's visual prompts lose 30 points


def test_a_fraction_whose_text_prompts_do_not_beat_blind_cannot_pass():
    """The control: the same text success, but blind as good, so the claim cannot count (it would pass otherwise)."""
    trains = {0.0: "visual", 0.1: "labelled:0.1", 0.3: "labelled:0.3", 1.0: "text"}
    rows = {r["fraction"]: r for r in text_claims(_grid(blind_at_30=0.80), "s", "m", trains)}
    assert rows[0.3]["verdict"] == UNCLEAR and rows[0.3]["ungated_verdict"] == HOLDS
    assert smallest_fraction(list(rows.values())) is None


def test_smallest_fraction_needs_every_larger_fraction_to_hold_and_measured():
    rows = [{"fraction": 0.02, "verdict": HOLDS}, {"fraction": 0.1, "verdict": UNCLEAR}, {"fraction": 0.3, "verdict": HOLDS}]
    assert smallest_fraction(rows) == 0.3
    # 30% planned but without text cells: 10% holding is not an answer "from 10%"
    assert smallest_fraction([{"fraction": 0.1, "verdict": HOLDS}], [0.0, 0.1, 0.3, 1.0]) is None


def test_one_seed_decides_nothing_and_the_answer_says_so(tmp_path):
    episodes = {k: Episodes(v.seeds[:1], v.tasks, v.n[:1], v.successes[:1]) for k, v in _grid().items()}
    lines, _ = section(episodes, condition_intervals(episodes), tmp_path)
    answer = next(line for line in lines if line.startswith("**Answer.**"))
    assert "Not answered yet: no fraction's text claim is decided" in answer and "fewer than 2 seeds" in answer


def test_report_section_writes_the_figure_and_states_the_answer(tmp_path):
    episodes = _grid()
    lines, figures = section(episodes, condition_intervals(episodes), tmp_path)
    assert (tmp_path / figures["s m labelled fraction"]).stat().st_size > 1000
    answer = next(line for line in lines if line.startswith("**Answer.**"))
    assert "from 30% of the demos" in answer and "per fraction: 0% does not hold; 10% does not hold; 30% holds" in answer
    assert "comparable (within 10 points) with the visual-only policy's at 10%, 30% (per fraction" in answer
    assert "Seeds per fraction (0%, 10%, 30%, 100%): text 3/3/3/3; visual 3/3/3/3; blind 3/3/3/3." in lines
    assert sum(line.startswith("| ") and "%" in line.split("|")[1] for line in lines) == 4  # one row per fraction


def test_a_sweep_with_cells_missing_says_what_it_cannot_answer_yet(tmp_path):
    """Only a partially labelled policy finished: neither reference is there, so no answer is claimed."""
    episodes = {k: v for k, v in _grid().items() if k[2] == "labelled:0.1"}
    lines, _ = section(episodes, condition_intervals(episodes), tmp_path)
    answer = next(line for line in lines if line.startswith("**Answer.**"))
    assert "Not answered yet: the fully labelled policy" in answer
    assert "Whether visual prompts lose anything is not answered yet" in answer
