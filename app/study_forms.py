"""The study form of the admin pages: a config from the form (or pasted TOML), and back.

:func:`config_from_form` reads the new-study / edit-study form. :func:`edit_form_values` fills
the same form from a stored config; when the form cannot show everything the config holds
(conditions other than the three standard ones, corruption overrides, custom questionnaires,
demographics, consent, goals, ...) it also fills the TOML box with the whole config
(:func:`config_toml`), so saving the page never drops a setting silently.

The copilot parameter fields may be left blank: the condition then gets the task's preset
(:mod:`sim.tasks`, filled in when the study is resolved). :func:`form_context` gives the page
every task's preset, shown as the fields' placeholders for the chosen task.

Each copilot condition's checkpoint is a choice among the registered checkpoints of its policy
kind (:mod:`study.registry`; ``static/study_form.js`` shows those of the chosen task), posted as
``registry:NAME``; left at the default the condition runs the task's default checkpoint, as a
config without ``checkpoint`` does. A path can still be given in the TOML box.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from app.web import Form
from core.kinds import SEEDINGS
from policies.checkpoint_paths import REGISTRY_PREFIX, policy_kind_for, registry_name
from sim.tasks import TASK_NAMES
from study.config import ORDER_SCHEMES, StudyConfig, task_facts, task_preset
from study.corruption import CORRUPTION_KINDS
from study.errors import StudyConfigError
from study.registry import CheckpointInfo
from study.registry_configs import finders, resolve_with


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
        conditions.append(sb | _given(form, {"gamma": "sb_gamma"}) | _checkpoint(form, "sb"))
    if form.get("c_disco"):
        disco = {"label": "DiSCo", "copilot": "disco"}
        names = {"gamma": "disco_gamma", "rho": "disco_rho", "beta": "disco_beta"}
        disco |= _given(form, names)
        if form.get("disco_seeding", "").strip():
            disco["seeding"] = form["disco_seeding"].strip()
        conditions.append(disco | _checkpoint(form, "disco"))
    if not conditions:
        raise StudyConfigError("choose at least one condition")
    data["conditions"] = conditions
    return StudyConfig.parse(data, source="study form")


def _checkpoint(form: Form, prefix: str) -> dict[str, str]:
    """The condition's ``checkpoint`` from its choice (``registry:NAME``; blank: the default)."""
    chosen = form.get(f"{prefix}_checkpoint", "").strip()
    if not chosen:
        return {}
    if registry_name(chosen) is None:
        raise StudyConfigError(
            f"{prefix}_checkpoint: choose a registered checkpoint (registry:NAME), got "
            f"{chosen!r}; a path can be given in the TOML box"
        )
    return {"checkpoint": chosen}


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


# the checkpoint choice of each copilot condition: (field, copilot)
_CHECKPOINT_FIELDS: tuple[tuple[str, str], ...] = (
    ("sb_checkpoint", "state-based"),
    ("disco_checkpoint", "disco"),
)


def default_checkpoints(task: str) -> dict[str, str]:
    """The file each copilot condition's checkpoint choice defaults to (shown in its blank
    option): ``{"sb_checkpoint": "TASK-state-based.pt", "disco_checkpoint": ...}``."""
    return {name: f"{task}-{policy_kind_for(copilot)}.pt" for name, copilot in _CHECKPOINT_FIELDS}


def checkpoint_options(registered: Sequence[CheckpointInfo]) -> dict[str, list[dict[str, str]]]:
    """The choices of each checkpoint field: ``{field: [{value, task, label}, …]}``, every
    registered checkpoint of the field's policy kind (all tasks: the page shows the chosen
    task's), each labelled with its source, final loss and evaluation."""
    out: dict[str, list[dict[str, str]]] = {name: [] for name, _ in _CHECKPOINT_FIELDS}
    for name, copilot in _CHECKPOINT_FIELDS:
        for c in registered:
            if c.kind != policy_kind_for(copilot):
                continue
            loss = "" if c.final_loss is None else f", loss {c.final_loss:.3g}"
            summary = c.summary
            evaluated = "" if summary is None else f", {c.evaluation_line()}"
            out[name].append(
                {
                    "value": f"{REGISTRY_PREFIX}{c.name}",
                    "task": c.task,
                    "label": f"{c.name} ({c.source}{loss}{evaluated})",
                }
            )
    return out


def form_context(registered: Sequence[CheckpointInfo] = ()) -> dict[str, Any]:
    """What the study form's template needs besides the values: the choices of each select,
    every task's preset and default checkpoints (rendered into the page;
    ``static/study_form.js`` shows the chosen task's as the placeholders and hides the other
    tasks' checkpoints), and the checkpoint choices from ``registered``."""
    presets = {task: preset_fields(task) | default_checkpoints(task) for task in TASK_NAMES}
    return {
        "tasks": TASK_NAMES,
        "presets": presets,
        "presets_json": json.dumps(presets, sort_keys=True),
        "seedings": SEEDINGS,
        "corruptions": CORRUPTION_KINDS,
        "order_schemes": ORDER_SCHEMES,
        "checkpoint_options": checkpoint_options(registered),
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
    # blank: the task's default checkpoint
    "sb_checkpoint": "",
    "disco_checkpoint": "",
    "toml": "",
}


# ----------------------------------------------------------------------------- config → form
def _num(x: float | int) -> str:
    return format(x, ".15g")


def form_values(cfg: StudyConfig, registered: Sequence[CheckpointInfo] = ()) -> dict[str, str]:
    """The form fields that show ``cfg`` (best effort; see :func:`edit_form_values`); a
    condition's checkpoint shows as its entry in ``registered`` (same file and SHA-256)."""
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
    _, by_path = finders(registered)
    for c in cfg.conditions:
        if c.copilot == "none":
            values["c_none"] = "1"
            continue
        values["c_sb" if c.copilot == "state-based" else "c_disco"] = "1"
        entry = by_path(str(Path(c.checkpoint).resolve())) if c.checkpoint else None
        if entry is not None and c.checkpoint_sha256 in (None, entry.sha256):
            field = "sb_checkpoint" if c.copilot == "state-based" else "disco_checkpoint"
            values[field] = f"{REGISTRY_PREFIX}{entry.name}"
        for name, copilot, param in _PARAM_FIELDS:
            value = getattr(c, param) if copilot == c.copilot else None
            if value is None:
                continue
            shown = value if isinstance(value, str) else _num(value)
            values[name] = "" if shown == preset[name] else shown  # blank: the preset
    return values


def edit_form_values(
    stored: StudyConfig,
    registered: Sequence[CheckpointInfo] = (),
    roots: Sequence[Path] | None = None,
) -> tuple[dict[str, str], bool]:
    """The edit form for a stored (resolved) config: ``(values, needs_toml)``.

    The fields are filled from ``stored``; if reading them back (:func:`config_from_form`, with
    the stored seed, its registered checkpoints resolved against ``registered`` and its paths
    checked against the checkpoint folders ``roots``) does not give exactly ``stored``, the form
    cannot show everything and the TOML box is filled with the whole config (``needs_toml``
    True): it is used on save.
    """
    values = form_values(stored, registered)
    try:
        again = config_from_form(Form(list(values.items())))
        again = resolve_with(again, *finders(registered), verify_files=False)
        again = again.model_copy(update={"seed": stored.seed}).resolved(roots)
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
