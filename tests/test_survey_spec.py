"""A survey's answers are checked against the protocol's own survey spec (`SurveySpec.answers`),
which the live server uses to validate and store a participant's questionnaire."""

from __future__ import annotations

import pytest

from studies.protocol import SURVEY_ITEM_LENGTH, SurveySpec


def test_answers_become_store_rows_in_item_order():
    spec = SurveySpec(likert=("easy", "x" * 300), scale=5, free_text=("why?",))
    rows = spec.answers([1, 5], ["because"])
    assert rows == [
        ("easy", 1.0, None),
        ("x" * SURVEY_ITEM_LENGTH, 5.0, None),  # items are cut to the store's column
        ("why?", None, "because"),
    ]


@pytest.mark.parametrize(
    ("likert", "text", "message"),
    [
        ([3], ["t"], "expected 2 Likert answers, got 1"),
        ([3, 6], ["t"], "Likert answers must be 1..5"),
        ([0, 2], ["t"], "Likert answers must be 1..5"),
        ([3, 3], [], "expected 1 text answers, got 0"),
    ],
)
def test_answers_that_do_not_fit_the_questionnaire_are_refused(likert, text, message):
    spec = SurveySpec(likert=("a", "b"), scale=5, free_text=("why?",))
    with pytest.raises(ValueError, match=message):
        spec.answers(likert, text)
