"""The study form of the admin pages: a config from the form (or pasted TOML), and back.

:func:`config_from_form` reads the new-study / edit-study form. :func:`edit_form_values` fills
the same form from a stored config; when the form cannot show everything the config holds
(conditions other than the three standard ones, corruption overrides, custom questionnaires,
demographics, consent, goals, ...) it also fills the TOML box with the whole config
(:func:`config_toml`), so saving the page never drops a setting silently.

The copilot parameter fields may be left blank: the condition then gets the task's preset
(:mod:`sim.tasks`, filled in when the study is resolved). :func:`form_context` gives the page
every task's preset, shown as the fields' placeholders for the chosen task.
"""

from __future__ import annotations

import json
import re
import tomllib
from typing import Any

from app.web import Form
from core.kinds import SEEDINGS
from sim.tasks import TASK_NAMES
from study.config import ORDER_SCHEMES, StudyConfig, task_facts, task_preset
from study.corruption import CORRUPTION_KINDS
from study.errors import StudyConfigError


def _number(form: Form, name: str, kind: type = float, optional: bool = False) -> Any:
    raw = form.get(name, "").strip()
    if raw == "":
        if optional:
            return None
        raise StudyConfigError(f"{name}: a value is required")
    try:
        return kind(raw)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise StudyConfigError(f"{name}: must be {what} (got {raw!r})") from None


def config_from_form(form: Form) -> StudyConfig:
    """A study config from the new-study form, or from its pasted TOML when given."""
    pasted = form.get("toml", "").strip()
    if pasted:
        try:
            data = tomllib.loads(pasted)
        except tomllib.TOMLDecodeError as exc:
            raise StudyConfigError(f"cannot parse the pasted TOML: {exc}") from None
        return StudyConfig.parse(data, source="pasted study config")
    data: dict[str, Any] = {"task": form.get("task", "")}
    if form.get("name", "").strip():
        data["name"] = form["name"].strip()
    data["trials_per_condition"] = _number(form, "trials_per_condition", int)
    limit = _number(form, "time_limit_s", float, optional=True)
    if limit is not None:
        data["time_limit_s"] = limit
    data["practice"] = {"duration_s": _number(form, "practice_s", float)}
    data["corruption"] = {"kind": form.get("corruption", "paper")}
    data["order_scheme"] = form.get("order_scheme", "randomized-interleaved")
    conditions: list[dict[str, Any]] = []
    if form.get("c_none"):
        conditions.append({"label": "No Copilot", "copilot": "none"})
    if form.get("c_sb"):
        sb = {"label": "State-Based Copilot", "copilot": "state-based"}
        conditions.append(sb | _given(form, {"gamma": "sb_gamma"}))
    if form.get("c_disco"):
        disco = {"label": "DiSCo", "copilot": "disco"}
        names = {"gamma": "disco_gamma", "rho": "disco_rho", "beta": "disco_beta"}
        disco |= _given(form, names)
        if form.get("disco_seeding", "").strip():
            disco["seeding"] = form["disco_seeding"].strip()
        conditions.append(disco)
    if not conditions:
        raise StudyConfigError("choose at least one condition")
    data["conditions"] = conditions
    return StudyConfig.parse(data, source="study form")


def _given(form: Form, names: dict[str, str]) -> dict[str, float]:
    """The copilot parameters ``{param: field}`` whose fields are not blank (blank: preset)."""
    out = {}
    for param, name in names.items():
        value = _number(form, name, float, optional=True)
        if value is not None:
            out[param] = value
    return out


# the copilot parameter fields and the parameter each shows: (field, copilot, parameter)
_PARAM_FIELDS: tuple[tuple[str, str, str], ...] = (
    ("sb_gamma", "state-based", "gamma"),
    ("disco_gamma", "disco", "gamma"),
    ("disco_rho", "disco", "rho"),
    ("disco_beta", "disco", "beta"),
    ("disco_seeding", "disco", "seeding"),
)


def preset_fields(task: str) -> dict[str, str]:
    """The copilot parameter fields as ``task``'s preset fills them (the form's placeholders)."""
    out = {}
    for name, copilot, param in _PARAM_FIELDS:
        value = task_preset(task, copilot)[param]
        out[name] = value if isinstance(value, str) else _num(value)
    return out


def form_context() -> dict[str, Any]:
    """What the study form's template needs besides the values: the choices of each select and
    every task's preset (rendered into the page; ``static/study_form.js`` shows the chosen
    task's as the placeholders)."""
    presets = {task: preset_fields(task) for task in TASK_NAMES}
    return {
        "tasks": TASK_NAMES,
        "presets": presets,
        "presets_json": json.dumps(presets, sort_keys=True),
        "seedings": SEEDINGS,
        "corruptions": CORRUPTION_KINDS,
        "order_schemes": ORDER_SCHEMES,
    }


NEW_STUDY_DEFAULTS = {
    "task": "block-choice",
    "name": "",
    "trials_per_condition": "4",
    "time_limit_s": "",
    "practice_s": "300",
    "corruption": "paper",
    "order_scheme": "randomized-interleaved",
    "c_none": "1",
    "c_sb": "1",
    "c_disco": "1",
    # blank: the task's preset
    "sb_gamma": "",
    "disco_gamma": "",
    "disco_rho": "",
    "disco_beta": "",
    "disco_seeding": "",
    "toml": "",
}


# ----------------------------------------------------------------------------- config → form
def _num(x: float | int) -> str:
    return format(x, ".15g")


def form_values(cfg: StudyConfig) -> dict[str, str]:
    """The form fields that show ``cfg`` (best effort; see :func:`edit_form_values`)."""
    values = {**NEW_STUDY_DEFAULTS, "c_none": "", "c_sb": "", "c_disco": "", "toml": ""}
    default_limit = task_facts(cfg.task)["time_limit_s"]
    limit = cfg.time_limit_s
    values.update(
        task=cfg.task,
        name=cfg.name,
        trials_per_condition=str(cfg.trials_per_condition),
        time_limit_s="" if limit is None or limit == default_limit else _num(limit),
        practice_s=_num(cfg.practice.duration_s),
        corruption=cfg.corruption.kind,
        order_scheme=cfg.order_scheme,
    )
    preset = preset_fields(cfg.task)
    for c in cfg.conditions:
        if c.copilot == "none":
            values["c_none"] = "1"
            continue
        values["c_sb" if c.copilot == "state-based" else "c_disco"] = "1"
        for name, copilot, param in _PARAM_FIELDS:
            value = getattr(c, param) if copilot == c.copilot else None
            if value is None:
                continue
            shown = value if isinstance(value, str) else _num(value)
            values[name] = "" if shown == preset[name] else shown  # blank: the preset
    return values


def edit_form_values(stored: StudyConfig) -> tuple[dict[str, str], bool]:
    """The edit form for a stored (resolved) config: ``(values, needs_toml)``.

    The fields are filled from ``stored``; if reading them back (:func:`config_from_form`, with
    the stored seed) does not give exactly ``stored``, the form cannot show everything and the
    TOML box is filled with the whole config (``needs_toml`` True): it is used on save.
    """
    values = form_values(stored)
    try:
        again = config_from_form(Form(list(values.items())))
        again = again.model_copy(update={"seed": stored.seed}).resolved()
        same = again.snapshot() == stored.snapshot()
    except StudyConfigError:
        same = False
    if not same:
        values["toml"] = config_toml(stored.snapshot())
    return values, not same


# ----------------------------------------------------------------------------- TOML out
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _key(k: str) -> str:
    return k if _BARE_KEY.match(k) else json.dumps(k, ensure_ascii=False)


def _value(v: Any) -> str:
    """A TOML value (inline tables and arrays for nested data)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v or v in (float("inf"), float("-inf")):
            return "nan" if v != v else ("inf" if v > 0 else "-inf")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # JSON string escapes are valid TOML ones
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v if x is not None) + "]"
    if isinstance(v, dict):
        items = [f"{_key(k)} = {_value(x)}" for k, x in v.items() if x is not None]
        return "{" + ", ".join(items) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_list(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _table(lines: list[str], path: str, data: dict[str, Any], array: bool = False) -> None:
    simple = {k: v for k, v in data.items() if not isinstance(v, dict) and not _is_table_list(v)}
    lines.append(f"[[{path}]]" if array else f"[{path}]")
    lines.extend(f"{_key(k)} = {_value(v)}" for k, v in simple.items() if v is not None)
    for k, v in data.items():
        if isinstance(v, dict) or _is_table_list(v):
            if array:  # nested data inside an array of tables: inline
                lines.append(f"{_key(k)} = {_value(v)}")
            elif isinstance(v, dict):
                _table(lines, f"{path}.{_key(k)}", v)
            else:
                for item in v:
                    _table(lines, f"{path}.{_key(k)}", item, array=True)


def config_toml(data: dict[str, Any]) -> str:
    """``data`` (a config snapshot: JSON-like) as TOML; ``None`` values are left out (they
    mean "the default" in a study config). ``tomllib.loads`` reads it back equal."""
    lines: list[str] = []
    for k, v in data.items():
        if v is not None and not isinstance(v, dict) and not _is_table_list(v):
            lines.append(f"{_key(k)} = {_value(v)}")
    for k, v in data.items():
        if isinstance(v, dict):
            lines.append("")
            _table(lines, _key(k), v)
        elif _is_table_list(v):
            for item in v:
                lines.append("")
                _table(lines, _key(k), item, array=True)
    return "\n".join(lines) + "\n"
