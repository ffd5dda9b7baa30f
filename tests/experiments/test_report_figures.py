"""The ablation figure compares: a panel draws the conditions an ablation was measured in, not the reference's."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from robomutual.experiments.aggregate import Aggregate
from robomutual.experiments.report import CONDITIONS, _panel


def _agg(method: str, condition: str) -> tuple[tuple, Aggregate]:
    train, ev = condition.split("->")
    return ("ambiguous", method, train, ev), Aggregate("ambiguous", method, train, ev, (0, 1), (50.0, 60.0))


def _draw(aggs: dict, members: list[tuple[str, str]], reference: str | None) -> tuple[list[str], bool, int]:
    fig, ax = plt.subplots()
    try:
        drawn = _panel(ax, aggs, "ambiguous", members, "t", intervals={}, reference=reference)
        return drawn, ax.get_visible(), len(ax.patches)
    finally:
        plt.close(fig)


def test_an_ablation_panel_draws_only_the_conditions_its_ablations_were_measured_in():
    aggs = dict(_agg("robomutual", c) for c in CONDITIONS)  # the reference, measured everywhere
    aggs.update([_agg("delete", "visual->text"), _agg("no_collapse", "text->visual")])
    members = [("robomutual", "centralize"), ("delete", "delete"), ("no_collapse", "raw")]
    drawn, visible, bars = _draw(aggs, members, reference="robomutual")
    assert drawn == ["visual->text", "text->visual"] and visible
    assert bars == 3 * 2  # one bar per member and drawn condition (a missing one is a NaN-height bar)
    # without a reference (the main figure) every condition a member was measured in is drawn
    assert _draw(aggs, members, reference=None)[0] == list(CONDITIONS)


def test_an_ablation_panel_with_only_its_reference_measured_is_hidden():
    aggs = dict(_agg("robomutual", c) for c in CONDITIONS)
    drawn, visible, bars = _draw(aggs, [("robomutual", "cosine"), ("no_noise", "no noise")], reference="robomutual")
    assert drawn == [] and not visible and bars == 0
