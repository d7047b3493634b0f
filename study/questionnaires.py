"""Questionnaires as data: the one definition of every item a participant answers.

Two post-trial instruments (wording from the paper's Appendix A):

* ``ease-control-effect`` — Ease, Control, Effect on 1–5, 1 the most negative and 5 the most
  positive answer (the anchor words are ours; the paper only fixes their polarity);
* ``nasa-tlx`` — five NASA-TLX-derived items on 1–7, anchored 1 = "Very low", 7 = "Very high",
  except Frustration, asked with *reversed* anchors (1 = "Very high", 7 = "Very low").

Each item carries its scale, anchors and direction, and every stored answer copies them, so a
raw answer can always be read without this module. ``better`` is the desirable direction of the
stored value (the paper's arrows: Performance and Frustration are "higher is better");
``workload_sign`` is +1 where a higher stored value means more workload and -1 where it means
less, so ``scale_min + scale_max - r`` turns an item into "higher = more workload".

The demographics form is configurable (:class:`FormField`); its default is Appendix B's age, sex
and self-reported robotics experience (novice / intermediate / master), each optional to answer.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from study.errors import AnswerError

ECE = "ease-control-effect"
TLX = "nasa-tlx"
INSTRUMENTS: tuple[str, ...] = (ECE, TLX)


def _shown(value: object) -> str:
    """``value`` as an error message quotes it: its repr, cut short (a form field can be long)."""
    try:
        text = repr(value)
    except ValueError:  # an int past Python's 4300-digit conversion limit
        return "a number too long to show"
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class Item:
    """One Likert item: its wording, integer scale, anchors and direction."""

    instrument: str
    key: str  # the long-table column
    label: str
    prompt: str
    scale_min: int
    scale_max: int
    anchor_low: str  # the meaning of scale_min
    anchor_high: str  # the meaning of scale_max
    better: Literal["higher", "lower"]
    reversed_anchors: bool = False
    workload_sign: Literal[1, -1] | None = None

    def check(self, value: object) -> int:
        """``value`` as an int on this item's scale; raises :class:`AnswerError` otherwise."""
        wrong = AnswerError(f"{self.key}: answer must be an integer, got {_shown(value)}")
        if isinstance(value, bool) or not isinstance(value, int | float | str):
            raise wrong
        if isinstance(value, str):
            try:
                value = int(value)
            except ValueError:
                pass  # "3.0", "inf", "nan": the float rules below
        if isinstance(value, int):
            answer = value
        else:
            # "inf", "1e400" and NaN parse as floats that are no integer (int() of them raises)
            try:
                number = float(value)
            except (ValueError, OverflowError):
                raise wrong from None
            if not math.isfinite(number) or number != int(number):
                raise wrong
            answer = int(number)
        if not self.scale_min <= answer <= self.scale_max:
            raise AnswerError(
                f"{self.key}: {_shown(answer)} is outside the scale "
                f"{self.scale_min}–{self.scale_max}"
            )
        return answer

    def scale(self) -> dict[str, Any]:
        """What is stored beside each raw answer."""
        return {
            "scale_min": self.scale_min,
            "scale_max": self.scale_max,
            "anchor_low": self.anchor_low,
            "anchor_high": self.anchor_high,
            "better": self.better,
            "reversed_anchors": self.reversed_anchors,
        }


def _tlx(key: str, label: str, prompt: str, better: str, *, reverse: bool = False) -> Item:
    low, high = ("Very high", "Very low") if reverse else ("Very low", "Very high")
    more_is_more_work = better == "lower"
    return Item(
        instrument=TLX,
        key=key,
        label=label,
        prompt=prompt,
        scale_min=1,
        scale_max=7,
        anchor_low=low,
        anchor_high=high,
        better=better,  # type: ignore[arg-type]
        reversed_anchors=reverse,
        workload_sign=1 if more_is_more_work else -1,
    )


ITEMS: tuple[Item, ...] = (
    Item(ECE, "ease", "Ease", "How easy was the task?", 1, 5, "Very difficult", "Very easy",
         "higher"),
    Item(ECE, "control", "Control", "How in control did you feel when performing the task?", 1, 5,
         "Not at all in control", "Completely in control", "higher"),
    Item(ECE, "effect", "Effect",
         "How much do you believe your inputs affected the trajectory of the robotic arm?", 1, 5,
         "Not at all", "Completely", "higher"),
    _tlx("mental_demand", "Mental Demand", "How mentally demanding was the task?", "lower"),
    _tlx("physical_demand", "Physical Demand", "How physically demanding was the task?", "lower"),
    _tlx("effort", "Effort",
         "How hard did you have to work (mentally and physically) to accomplish your level of "
         "performance?", "lower"),
    _tlx("performance", "Performance",
         "How successful were you in accomplishing what you were asked to do?", "higher"),
    _tlx("frustration", "Frustration",
         "How insecure, discouraged, irritated, stressed, or annoyed were you during the task?",
         "higher", reverse=True),
)  # fmt: skip

ITEMS_BY_KEY: Mapping[str, Item] = {item.key: item for item in ITEMS}
ITEM_KEYS: tuple[str, ...] = tuple(item.key for item in ITEMS)


def instrument_items(instrument: str) -> tuple[Item, ...]:
    """The items of ``instrument`` in the order they are shown."""
    if instrument not in INSTRUMENTS:
        raise AnswerError(f"unknown instrument {instrument!r}; expected one of {list(INSTRUMENTS)}")
    return tuple(item for item in ITEMS if item.instrument == instrument)


def check_answers(instruments: list[str], answers: Mapping[str, object]) -> dict[str, int]:
    """Validate a full page of answers for ``instruments``: every item once, each in range.

    Returns ``{item key: int}``; raises :class:`AnswerError` naming the unknown, missing or
    out-of-range items.
    """
    due = [item for name in instruments for item in instrument_items(name)]
    due_keys = {item.key for item in due}
    unknown = sorted(set(answers) - due_keys)
    if unknown:
        raise AnswerError(f"unexpected items {unknown}; this page asks {sorted(due_keys)}")
    missing = [item.key for item in due if item.key not in answers]
    if missing:
        raise AnswerError(f"missing answers for items {missing}")
    return {item.key: item.check(answers[item.key]) for item in due}


# --- demographics --------------------------------------------------------------------------


class Choice(BaseModel):
    """One option of a choice field: the stored value and what the participant reads."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)
    value: str
    """What is stored (and exported) when this option is chosen."""
    label: str
    """What the participant reads."""


class FormField(BaseModel):
    """One field of the demographics form. Unanswered optional fields are stored as declined.

    Each field is one table of the ``[[demographics]]`` array; the answers are exported with the
    participants. A choice field lists its options as ``[[demographics.choices]]`` tables.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)
    name: str = Field(min_length=1, pattern=r"^[a-z][a-z0-9_]*$")
    """The answer's key in the export: lower case letters, digits and ``_``, starting with a
    letter; unique within the form."""
    prompt: str
    """The question the participant reads."""
    kind: Literal["integer", "choice", "text"] = "text"
    """``integer`` (a whole number, within ``min`` / ``max``), ``choice`` (one of ``choices``)
    or ``text`` (free text, at most 500 characters)."""
    choices: tuple[Choice, ...] = ()
    """The options of a ``choice`` field (required for it, not allowed otherwise)."""
    min: int | None = None
    """The smallest accepted answer of an ``integer`` field; left out: no bound."""
    max: int | None = None
    """The largest accepted answer of an ``integer`` field; left out: no bound."""
    required: bool = False
    """Whether an answer is required; an optional field left empty is stored as declined."""

    @model_validator(mode="after")
    def _consistent(self) -> FormField:
        if self.kind == "choice" and not self.choices:
            raise ValueError(f"field {self.name!r} is a choice field without choices")
        if self.kind != "choice" and self.choices:
            raise ValueError(f"field {self.name!r} has choices but is of kind {self.kind!r}")
        if self.min is not None and self.max is not None and self.min > self.max:
            raise ValueError(f"field {self.name!r} has min > max")
        return self

    def check(self, value: object) -> str | None:
        """``value`` as the stored text (None = declined); raises :class:`AnswerError`."""
        if value is None or (isinstance(value, str) and value.strip() == ""):
            if self.required:
                raise AnswerError(f"{self.name}: an answer is required")
            return None
        if self.kind == "integer":
            wrong = AnswerError(f"{self.name}: must be a whole number, got {_shown(value)}")
            if isinstance(value, bool):
                raise wrong
            try:
                number = int(str(value).strip())
            except ValueError:  # also "inf", "nan", "1e400" and over 4300 digits
                raise wrong from None
            if (self.min is not None and number < self.min) or (
                self.max is not None and number > self.max
            ):
                raise AnswerError(f"{self.name}: {number} is outside {self.min}–{self.max}")
            return str(number)
        text = str(value).strip()
        if self.kind == "choice":
            allowed = [c.value for c in self.choices]
            if text not in allowed:
                raise AnswerError(f"{self.name}: {text!r} is not one of {allowed}")
            return text
        if len(text) > 500:
            raise AnswerError(f"{self.name}: answer longer than 500 characters")
        return text


EXPERIENCE_CHOICES: tuple[Choice, ...] = (
    Choice(value="novice", label="Novice: no experience controlling robotic arms"),
    Choice(
        value="intermediate",
        label="Intermediate: controlled robots for tasks (e.g., data collection or user studies)",
    ),
    Choice(value="master", label="Master: collected data and trained successful robot policies"),
)


def default_demographics() -> tuple[FormField, ...]:
    """Appendix B's form: age, sex, robotics experience — each optional to answer."""
    return (
        FormField(name="age", prompt="Age (years)", kind="integer", min=18, max=120),
        FormField(
            name="sex",
            prompt="Sex",
            kind="choice",
            choices=(
                Choice(value="female", label="Female"),
                Choice(value="male", label="Male"),
                Choice(value="other", label="Other"),
            ),
        ),
        FormField(
            name="robotics_experience",
            prompt="Robotics experience",
            kind="choice",
            choices=EXPERIENCE_CHOICES,
        ),
    )


def check_demographics(
    form: tuple[FormField, ...] | list[FormField], answers: Mapping[str, object]
) -> dict[str, str | None]:
    """Validate demographics against ``form``; every field gets an entry (None = declined)."""
    names = {f.name for f in form}
    unknown = sorted(set(answers) - names)
    if unknown:
        raise AnswerError(f"unexpected demographics fields {unknown}; the form has {sorted(names)}")
    return {f.name: f.check(answers.get(f.name)) for f in form}
