"""Questionnaire definitions: the paper's wording and scales, validation, and the contract with
the analysis catalogue (directions must agree)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from analysis.columns import MEASURES
from study.errors import AnswerError
from study.questionnaires import (
    ECE,
    ITEMS,
    ITEMS_BY_KEY,
    TLX,
    check_answers,
    check_demographics,
    default_demographics,
    instrument_items,
)

PAPER = Path(__file__).resolve().parents[1].parent / "shared" / "paper" / "DiSCo-HRI26.tex"


def test_instruments_scales_and_anchors() -> None:
    assert [i.key for i in instrument_items(ECE)] == ["ease", "control", "effect"]
    assert [i.key for i in instrument_items(TLX)] == [
        "mental_demand",
        "physical_demand",
        "effort",
        "performance",
        "frustration",
    ]
    for item in instrument_items(ECE):
        assert (item.scale_min, item.scale_max, item.better) == (1, 5, "higher")
    for item in instrument_items(TLX):
        assert (item.scale_min, item.scale_max) == (1, 7)
    frustration = ITEMS_BY_KEY["frustration"]
    assert frustration.reversed_anchors
    assert (frustration.anchor_low, frustration.anchor_high) == ("Very high", "Very low")
    mental = ITEMS_BY_KEY["mental_demand"]
    assert (mental.anchor_low, mental.anchor_high) == ("Very low", "Very high")
    assert not mental.reversed_anchors


@pytest.mark.skipif(not PAPER.is_file(), reason="the paper is not beside this checkout")
def test_wording_is_the_papers_appendix_a() -> None:
    text = PAPER.read_text(encoding="utf-8")
    appendix = text[text.index("Questionnaires Used in User Studies") :]
    quoted = re.findall(r'\\textit\{([^}:]*):\}\s*"([^"]+)"', appendix)
    wording = {label.strip(): prompt.strip() for label, prompt in quoted}
    assert len(wording) == 8
    for item in ITEMS:
        assert wording[item.label] == item.prompt


def test_directions_agree_with_the_analysis_catalogue() -> None:
    for item in ITEMS:
        measure = MEASURES[item.key]
        assert measure.direction == (1 if item.better == "higher" else -1), item.key
        assert measure.scale == (float(item.scale_min), float(item.scale_max))
        if item.instrument == TLX:
            assert measure.workload_sign == item.workload_sign, item.key


def test_answers_are_range_checked_and_complete() -> None:
    good = {"ease": 1, "control": 5, "effect": "3"}
    assert check_answers([ECE], good) == {"ease": 1, "control": 5, "effect": 3}
    with pytest.raises(AnswerError, match="control: 6 is outside the scale 1–5"):
        check_answers([ECE], {**good, "control": 6})
    with pytest.raises(AnswerError, match="ease: 0 is outside"):
        check_answers([ECE], {**good, "ease": 0})
    with pytest.raises(AnswerError, match="must be an integer"):
        check_answers([ECE], {**good, "ease": 2.5})
    with pytest.raises(AnswerError, match="must be an integer"):
        check_answers([ECE], {**good, "ease": True})
    with pytest.raises(AnswerError, match=r"missing answers for items \['effect'\]"):
        check_answers([ECE], {"ease": 1, "control": 2})
    with pytest.raises(AnswerError, match="unexpected items"):
        check_answers([ECE], {**good, "frustration": 3})
    with pytest.raises(AnswerError, match="frustration: 8 is outside the scale 1–7"):
        check_answers([TLX], {k.key: 8 if k.key == "frustration" else 4 for k in ITEMS[3:]})


NON_FINITE = ["inf", "-inf", "1e400", "-1e400", "NaN", "nan"]


@pytest.mark.parametrize("text", NON_FINITE)
def test_non_finite_answers_are_answer_errors_as_json_and_as_form_text(text: str) -> None:
    # as a form field (text) and as JSON decodes it (1e400 and Infinity are floats, inf)
    good = {"ease": 1, "control": 5, "effect": 3}
    as_json = json.loads(text.replace("inf", "Infinity").replace("nan", "NaN"))
    for value in (text, as_json):
        with pytest.raises(AnswerError, match="ease: answer must be an integer"):
            check_answers([ECE], {**good, "ease": value})
        with pytest.raises(AnswerError, match="age: must be a whole number"):
            check_demographics(default_demographics(), {"age": value})
    for huge in (10**400, str(10**400)):  # a whole number, just far off the scale
        with pytest.raises(AnswerError, match=r"ease: '?10+\.\.\. is outside the scale 1–5"):
            check_answers([ECE], {**good, "ease": huge})


def test_default_demographics_are_appendix_b_and_optional() -> None:
    form = default_demographics()
    experience = next(f for f in form if f.name == "robotics_experience")
    assert [c.value for c in experience.choices] == ["novice", "intermediate", "master"]
    assert check_demographics(form, {}) == {"age": None, "sex": None, "robotics_experience": None}
    assert check_demographics(form, {"age": "24", "robotics_experience": "master"}) == {
        "age": "24",
        "sex": None,
        "robotics_experience": "master",
    }
    with pytest.raises(AnswerError, match="age: 7 is outside"):
        check_demographics(form, {"age": 7})
    with pytest.raises(AnswerError, match="robotics_experience: 'guru' is not one of"):
        check_demographics(form, {"robotics_experience": "guru"})
    with pytest.raises(AnswerError, match="unexpected demographics fields"):
        check_demographics(form, {"shoe_size": 44})
