"""Checking a study config file without creating anything (``disco study validate FILE``).

:func:`check_study_config` reads a ``.toml`` / ``.json`` study config the way ``disco study
create`` does and collects every problem it can find instead of stopping at the first: syntax
errors with their line and column, each invalid field with its path (``conditions[1].gamma``),
the checks :meth:`StudyConfig.resolved` makes (among them that every given checkpoint lies
inside the checkpoint folders), and — unless told not to — each copilot condition's
checkpoint: that the file exists, is a policy of the copilot's kind for the task's
observation and action sizes, and that the copilot can be built from it with the condition's
parameters. Nothing is written and no database is opened.

Warnings are things a study can run with but an experimenter likely did not mean, such as goals
that cannot be balanced over a condition's trials; they do not make a config invalid.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from study.config import ConditionConfig, StudyConfig, task_facts, validation_problems
from study.errors import StudyConfigError

_CORRUPT = re.compile(r"(is corrupt or truncated): .*", re.DOTALL)
_TOML_POSITION = re.compile(r"^(?P<msg>.*) \(at line (?P<line>\d+), column (?P<col>\d+)\)$")


@dataclass
class ValidationReport:
    """What :func:`check_study_config` found in one file."""

    path: Path
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    config: StudyConfig | None = None
    checkpoints: dict[str, str] = field(default_factory=dict)  # condition path -> file checked

    @property
    def ok(self) -> bool:
        """True when the file has no problem (warnings allowed)."""
        return not self.problems

    def lines(self) -> list[str]:
        """The report as printed: one ``FILE: problem`` line each, or a one-line summary."""
        out = [f"{self.path}: {_one_line(p)}" for p in self.problems]
        out += [f"{self.path}: warning: {_one_line(w)}" for w in self.warnings]
        if self.ok:
            out.append(f"{self.path}: OK: {self.summary()}")
        return out

    def summary(self) -> str:
        """One line on what the valid config describes."""
        cfg = self.config
        if cfg is None:
            return ""
        facts = task_facts(cfg.task)
        n = len(cfg.conditions)
        goals = cfg.goals if cfg.goals is not None else facts["goals"]
        limit = cfg.time_limit_s if cfg.time_limit_s is not None else facts["time_limit_s"]
        practice = (
            f"{cfg.practice.duration_s:g} s practice" if cfg.practice.duration_s else "no practice"
        )
        k = len(self.checkpoints)
        checked = f", {k} checkpoint{'s' * (k != 1)} checked" if k else ""
        return (
            f"{cfg.task}, {n} condition{'s' * (n != 1)} × {cfg.trials_per_condition} trials "
            f"= {n * cfg.trials_per_condition} trials of ≤ {limit:g} s, {len(goals)} goals, "
            f"{cfg.order_scheme}, {practice}{checked}"
        )


def _one_line(text: str) -> str:
    return " ".join(text.split())


def check_study_config(path: str | Path, *, checkpoints: bool = True) -> ValidationReport:
    """Every problem of the study config at ``path`` (see the module docstring); never raises
    for bad input. ``checkpoints=False`` skips the checkpoint files (no torch import)."""
    report = ValidationReport(Path(path))
    data = _read(report)
    if data is None:
        return report
    try:
        cfg = StudyConfig.model_validate(data)
    except ValidationError as exc:
        report.problems += validation_problems(exc)
        return report
    outside = cfg.checkpoint_problems()  # each on its own line (resolved() joins them)
    if outside:
        report.problems += outside
        return report
    try:
        cfg.resolved()
    except StudyConfigError as exc:
        report.problems.append(str(exc).removeprefix("invalid study config: "))
        return report
    report.config = cfg
    report.warnings += _warnings(cfg)
    report.warnings += _registered(cfg)
    if checkpoints:
        _check_checkpoints(cfg, report)
    return report


def _read(report: ValidationReport) -> dict[str, Any] | None:
    p = report.path
    suffix = p.suffix.lower()
    if suffix not in (".toml", ".json"):
        report.problems.append("a study config must end in .toml or .json")
        return None
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        report.problems.append(f"cannot read: not UTF-8 text ({exc.reason} at byte {exc.start})")
        return None
    except OSError as exc:
        report.problems.append(f"cannot read: {exc.strerror or exc}")
        return None
    try:
        data = tomllib.loads(text) if suffix == ".toml" else json.loads(text)
    except tomllib.TOMLDecodeError as exc:
        message, where = str(exc), ""
        if m := _TOML_POSITION.match(message):
            message, where = m["msg"], f"line {m['line']}, column {m['col']}: "
        elif message.endswith(" (at end of document)"):
            message = message.removesuffix(" (at end of document)")
            where = f"line {max(1, len(text.splitlines()))} (end of file): "
        report.problems.append(f"{where}TOML syntax error: {message}")
        return None
    except json.JSONDecodeError as exc:
        report.problems.append(
            f"line {exc.lineno}, column {exc.colno}: JSON syntax error: {exc.msg}"
        )
        return None
    if not isinstance(data, dict):
        report.problems.append("expected a table/object at the top level")
        return None
    return data


def _warnings(cfg: StudyConfig) -> list[str]:
    out = []
    goals = cfg.goals if cfg.goals is not None else tuple(task_facts(cfg.task)["goals"])
    if cfg.trials_per_condition % len(goals):
        out.append(
            f"trials_per_condition: {cfg.trials_per_condition} is not a multiple of the "
            f"{len(goals)} goals, so a condition meets some goals once more than others"
        )
    return out


def _registered(cfg: StudyConfig) -> list[str]:
    """A note for each ``registry:NAME`` checkpoint: only the database can say which file it
    is, so it is checked when the study is created, not here."""
    from policies.checkpoint_paths import registry_name

    return [
        f"{where}.checkpoint: {c.checkpoint!r} is checked when the study is created (its task "
        "and kind, from the database's registry); this check opens no database"
        for where, c in _copilot_conditions(cfg)
        if registry_name(c.checkpoint) is not None
    ]


def _copilot_conditions(cfg: StudyConfig) -> list[tuple[str, ConditionConfig]]:
    return [(where, c) for where, c in cfg.named_conditions() if c.copilot != "none"]


def _check_checkpoints(cfg: StudyConfig, report: ValidationReport) -> None:
    """Load each copilot condition's checkpoint (once per file and kind) and build its copilot."""
    conditions = _copilot_conditions(cfg)
    if not conditions:
        return
    from policies.checkpoint import CheckpointError, load_checkpoint, policy_kind_for
    from policies.checkpoint_paths import registry_name
    from policies.copilots import BatchCopilot, CopilotConfig
    from study.runner import checkpoint_path

    facts = task_facts(cfg.task)
    loaded: dict[tuple[Path, str], Any] = {}
    for where, cond in conditions:
        if registry_name(cond.checkpoint) is not None:
            continue  # a warning says so (_registered)
        kind = policy_kind_for(cond.copilot)
        given = "" if cond.checkpoint else " (left out: the default)"
        try:
            path = checkpoint_path(cond, cfg.task)
        except CheckpointError as exc:  # outside the checkpoint folders: not looked at
            report.problems.append(f"{where}.checkpoint: {exc}")
            continue
        try:
            key = (path.resolve(), kind)
            if key not in loaded:
                loaded[key] = load_checkpoint(
                    path,
                    kind=kind,
                    obs_dim=len(facts["obs_fields"]),
                    action_dim=len(facts["action_fields"]),
                    task=cfg.task,
                )
            ckpt = loaded[key]
        except CheckpointError as exc:
            hint = ""
            if cond.checkpoint and not Path(cond.checkpoint).is_absolute() and not path.exists():
                hint = f"; a relative path is resolved from the working directory {Path.cwd()}"
            # torch's unpickling errors run to paragraphs of advice that does not apply here
            message = _CORRUPT.sub(r"\1 (torch.load cannot read it)", str(exc))
            report.problems.append(f"{where}.checkpoint{given}: {message}{hint}")
            continue
        params = {k: v for k, v in cond.copilot_params().items() if v is not None}
        try:
            config = CopilotConfig.preset(cfg.task, cond.copilot, **params)
            # eager network, process threads left alone: only the copilot's own checks run
            config = config.with_overrides(fast=False, threads=None)
            BatchCopilot(config, ckpt.policy(fast=False))
        except ValueError as exc:
            report.problems.append(f"{where}: {exc}")
            continue
        report.checkpoints[where] = str(path)


def validate_files(paths: list[Path], *, checkpoints: bool = True) -> list[ValidationReport]:
    """:func:`check_study_config` of each path; an unexpected error becomes a problem line."""
    reports = []
    for path in paths:
        try:
            reports.append(check_study_config(path, checkpoints=checkpoints))
        except Exception as exc:  # a bug here must still not print a traceback at the user
            reports.append(
                ValidationReport(
                    Path(path), problems=[f"internal error: {type(exc).__name__}: {exc}"]
                )
            )
    return reports
