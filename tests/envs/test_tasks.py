"""Suite and instruction data: complete, unambiguous text, resolvable experts."""

from __future__ import annotations

import pytest

from robomutual.envs.experts import make_expert
from robomutual.envs.tasks import all_task_names, families, get_task, instructions, suite_tasks
from robomutual.errors import InputError


def test_suites_have_the_promised_sizes():
    assert len(suite_tasks("mt10")) == 10
    assert len(suite_tasks("mt50")) == 48  # soccer and stick-pull excluded: experts below 90%
    ambiguous = suite_tasks("ambiguous")
    assert len(ambiguous) >= 8
    assert all(len(tasks) >= 2 for tasks in families("ambiguous").values())


def test_every_task_has_an_instruction_and_five_distinct_paraphrases():
    texts = instructions()
    assert sorted(texts) == all_task_names()
    seen: set[str] = set()
    for name, (canonical, *paraphrases) in texts.items():
        assert canonical and len(paraphrases) >= 5, name
        assert canonical not in paraphrases
        for t in (canonical, *paraphrases):
            assert t == t.strip() and t not in seen, f"{t!r} is not unique"
            seen.add(t)


@pytest.mark.parametrize("name", all_task_names())
def test_every_task_has_a_scripted_expert(name):
    assert callable(make_expert(name).get_action)


def test_unknown_names_fail_with_the_choices():
    with pytest.raises(InputError, match="unknown task 'fly' in suite 'mt10'; its tasks are: reach, push"):
        get_task("mt10", "fly")
    with pytest.raises(InputError, match="unknown suite 'mt99'"):
        suite_tasks("mt99")
