"""Surrogate pilots: simulated humans that drive the tasks for evaluation and for bots.

A surrogate pilot is the task's goal-conditioned scripted expert, made human-like by
:class:`HumanModel`, and then corrupted by the one corruption model (:mod:`study.corruption`)
exactly as a participant's input would be.

The human model acts on what the pilot sees and on what it pushes:

- *seeing*: the gripper's depth — its position along the line of sight of the participant's
  view (:attr:`sim.tasks.TaskSpec.depth_axis`), which a screen does not show — is misjudged by a
  slowly varying error (``depth_error``, with correlation time ``depth_error_s``);
  the pilot may first head for a wrong object or place (``wrong_object_rate``,
  ``wrong_place_rate``) and notice after ``notice_s`` on average;
- *pushing*: reaction lag, gain, overshoot, a deadband under which no correction is made,
  AR(1) noise, and pauses (``pause_rate`` per second, ``pause_s`` long on average) in which the
  hands rest.

Every behaviour beyond lag, gain, overshoot and noise defaults to off, so
``HumanModel.for_task(task)`` is the ``corrupted`` pilot's model as it always was.

Pilot kinds (the ``--pilot`` flag): ``clean`` — the expert alone, no imperfection, no corruption;
``corrupted`` — imperfect human + the paper's corruption; ``broken-pedal`` — imperfect human +
the broken pedal; ``calibrated`` — the human model fitted to the paper's No Copilot rows
(:mod:`study.pilot_fit`, parameters shipped in ``study/calibrated_pilots.json``) + the paper's
corruption. A pilot fitted to a study is stored under a name (:mod:`study.pilot_store`) and
resolved by :func:`study.pilot_store.resolve_pilot`. Each pilot holds a batch of N episodes;
per-episode seeds make a batch behave exactly like N single episodes with the same seeds.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields, replace
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from core.kinds import PILOT_KINDS
from sim.tasks import make_expert, task_spec
from study.corruption import CorruptionConfig, Corruptor

#: The fitted human models of the ``calibrated`` pilot, with their fit (written by ``disco pilots
#: fit --paper TASK --write-calibrated``).
CALIBRATED_FILE = Path(__file__).with_name("calibrated_pilots.json")


class PilotConfigError(ValueError):
    """An unknown pilot kind or an out-of-range human-model parameter."""


@dataclass(frozen=True)
class HumanModel:
    """Human-like imperfection layered on the expert (see the module docstring).

    ``lag_frames``: the pilot acts on what the expert would have done this many frames ago.
    ``gain``: how hard the pilot pushes the motion axes relative to the expert (the gripper axis
    is exempt — it is a button). ``overshoot``: over-reaction to changes of the intended command,
    ``c_t = e_t + overshoot · (e_t − e_{t−1})``. ``deadband``: motion commands smaller than this
    (a fraction of full scale) are not made. ``noise_std`` / ``noise_corr``: an AR(1) noise added
    to every axis, ``noise_corr`` its per-frame correlation. ``pause_rate`` (per second) /
    ``pause_s`` (mean, s): pauses with the hands at rest. ``depth_error`` (m) /
    ``depth_error_s`` (s): the misjudged depth of the gripper. ``wrong_object_rate`` /
    ``wrong_place_rate``: the chance of first heading for another object / place;
    ``notice_s``: mean time until the mistake is noticed.
    """

    lag_frames: int = 1
    gain: float = 1.0
    overshoot: float = 0.5
    noise_std: float = 0.05
    noise_corr: float = 0.8
    deadband: float = 0.0
    pause_rate: float = 0.0
    pause_s: float = 1.0
    depth_error: float = 0.0
    depth_error_s: float = 2.0
    wrong_object_rate: float = 0.0
    wrong_place_rate: float = 0.0
    notice_s: float = 5.0

    def __post_init__(self) -> None:
        checks: dict[str, tuple[bool, str]] = {
            "lag_frames": (0 <= self.lag_frames <= 50, "in [0, 50]"),
            "gain": (self.gain > 0, "> 0"),
            "overshoot": (self.overshoot >= 0, ">= 0"),
            "noise_std": (self.noise_std >= 0, ">= 0"),
            "noise_corr": (0.0 <= self.noise_corr < 1.0, "in [0, 1)"),
            "deadband": (0.0 <= self.deadband < 1.0, "in [0, 1)"),
            "pause_rate": (self.pause_rate >= 0, ">= 0"),
            "pause_s": (self.pause_s > 0, "> 0"),
            "depth_error": (self.depth_error >= 0, ">= 0"),
            "depth_error_s": (self.depth_error_s > 0, "> 0"),
            "wrong_object_rate": (0.0 <= self.wrong_object_rate <= 1.0, "in [0, 1]"),
            "wrong_place_rate": (0.0 <= self.wrong_place_rate <= 1.0, "in [0, 1]"),
            "notice_s": (self.notice_s > 0, "> 0"),
        }
        for name, (ok, rule) in checks.items():
            value = getattr(self, name)
            if not (ok and math.isfinite(value)):
                raise PilotConfigError(f"human.{name} must be {rule}, got {value}")

    @classmethod
    def perfect(cls) -> HumanModel:
        return cls(lag_frames=0, gain=1.0, overshoot=0.0, noise_std=0.0, noise_corr=0.0)

    @classmethod
    def for_task(cls, task: str) -> HumanModel:
        """The default imperfect human for ``task``: its gain is the task's ``pilot_gain``
        (:class:`sim.tasks.TaskSpec`)."""
        return cls(gain=task_spec(task).pilot_gain)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> HumanModel:
        unknown = set(values) - set(human_parameters())
        if unknown:
            raise PilotConfigError(
                f"unknown human-model parameter(s) {sorted(unknown)}; "
                f"expected some of {human_parameters()}"
            )
        return cls(**{k: _coerce(k, v) for k, v in values.items()})

    def with_overrides(self, overrides: dict[str, float]) -> HumanModel:
        """This model with ``overrides`` (name → value) applied; unknown names are errors."""
        if not overrides:
            return self
        return HumanModel.from_dict({**asdict(self), **overrides})


def human_parameters() -> tuple[str, ...]:
    """Every human-model parameter, in declaration order (what ``--pilot-set`` accepts)."""
    return tuple(f.name for f in fields(HumanModel))


def _coerce(name: str, value: Any) -> float | int:
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise PilotConfigError(f"human.{name} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise PilotConfigError(f"human.{name} must be a finite number, got {value!r}")
    if name == "lag_frames":
        if number != int(number):
            raise PilotConfigError(f"human.lag_frames must be a whole number, got {value!r}")
        return int(number)
    return number


def parse_pilot_sets(items: list[str] | tuple[str, ...] | None) -> dict[str, float]:
    """``["gain=0.3", "pause_rate=0.2"]`` → ``{"gain": 0.3, "pause_rate": 0.2}``, validated."""
    out: dict[str, float] = {}
    for item in items or ():
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or not name:
            raise PilotConfigError(f"--pilot-set takes NAME=VALUE, got {item!r}")
        if name not in human_parameters():
            raise PilotConfigError(
                f"unknown human-model parameter {name!r}; expected one of {human_parameters()}"
            )
        out[name] = _coerce(name, value.strip())
    HumanModel().with_overrides(out)  # range checks
    return out


def inert_parameters(task: str) -> set[str]:
    """The human-model parameters that change nothing on ``task``: the depth error where the task
    has no line of sight to misjudge, a mistaken object or place where its goals have none."""
    spec = task_spec(task)
    inert: set[str] = set()
    if not spec.depth_axis:
        inert |= {"depth_error", "depth_error_s"}
    parts = [spec.goal_parts(g) for g in spec.goals]
    if all(o is None for o, _ in parts):
        inert.add("wrong_object_rate")
    if all(p is None for _, p in parts):
        inert.add("wrong_place_rate")
    if {"wrong_object_rate", "wrong_place_rate"} <= inert:
        inert.add("notice_s")
    return inert


def check_applies(overrides: dict[str, float] | set[str], task: str) -> None:
    """:class:`PilotConfigError` for a parameter set on ``task`` where it changes nothing."""
    inert = sorted(set(overrides) & inert_parameters(task))
    if inert:
        verb = "changes" if len(inert) == 1 else "change"
        raise PilotConfigError(f"{', '.join(inert)} {verb} nothing on {task}")


@cache
def _calibrated_table() -> dict[str, Any]:
    if not CALIBRATED_FILE.exists():
        return {}
    return json.loads(CALIBRATED_FILE.read_text())


def calibrated_fit(task: str) -> dict[str, Any]:
    """The shipped fit of the ``calibrated`` pilot for ``task`` (human model, residuals)."""
    table = _calibrated_table()
    if task not in table:
        raise PilotConfigError(
            f"no calibrated pilot for task {task!r} in {CALIBRATED_FILE.name}; "
            f"fit one with: disco pilots fit --paper {task} --write-calibrated"
        )
    return table[task]


@dataclass(frozen=True)
class PilotConfig:
    """Which surrogate pilot, with its human model and corruption (stored with every result).

    ``kind``: a pilot kind or the name of a stored pilot; ``overrides``: the ``--pilot-set``
    values already applied to ``human`` (kept so a result says what was changed).
    """

    kind: str = "corrupted"
    human: HumanModel = field(default_factory=HumanModel)
    corruption: CorruptionConfig = field(default_factory=CorruptionConfig)
    overrides: dict[str, float] = field(default_factory=dict, hash=False)

    @classmethod
    def named(
        cls, kind: str, task: str = "intersection", overrides: dict[str, float] | None = None
    ) -> PilotConfig:
        """The pilot behind ``--pilot KIND`` for ``task``, with ``overrides`` applied."""
        if kind == "clean":
            base = cls("clean", HumanModel.perfect(), CorruptionConfig.preset("none"))
        elif kind == "corrupted":
            base = cls("corrupted", HumanModel.for_task(task), CorruptionConfig.preset("paper"))
        elif kind == "broken-pedal":
            base = cls(
                "broken-pedal", HumanModel.for_task(task), CorruptionConfig.preset("broken-pedal")
            )
        elif kind == "calibrated":
            human = HumanModel.from_dict(calibrated_fit(task_spec(task).name)["human"])
            base = cls("calibrated", human, CorruptionConfig.preset("paper"))
        else:
            raise PilotConfigError(f"unknown pilot {kind!r}; expected one of {list(PILOT_KINDS)}")
        check_applies(overrides or {}, task)
        return base.with_overrides(overrides or {})

    def with_overrides(self, overrides: dict[str, float]) -> PilotConfig:
        if not overrides:
            return self
        return replace(
            self,
            human=self.human.with_overrides(overrides),
            overrides={**self.overrides, **overrides},
        )

    def as_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> PilotConfig:
        """The inverse of :meth:`as_dict` (a job's pilot travels as plain values)."""
        return cls(
            kind=str(values["kind"]),
            human=HumanModel.from_dict(values["human"]),
            corruption=CorruptionConfig(**values["corruption"]),
            overrides=dict(values.get("overrides") or {}),
        )


def as_pilot(pilot: PilotConfig | str, task: str) -> PilotConfig:
    """``pilot`` itself, or the pilot of kind ``pilot`` for ``task``."""
    return pilot if isinstance(pilot, PilotConfig) else PilotConfig.named(pilot, task)


class SurrogatePilots:
    """N simulated participants driving N episodes of one task.

    Each frame, :meth:`act` returns both the *raw* action (what the simulated human pushed) and
    the *corrupted* one (what the copilot receives), shape ``(N, action_dim)``.
    """

    def __init__(self, task: str, config: PilotConfig, seeds: list[int] | np.ndarray):
        self.task = task
        self.spec = task_spec(task)
        self.config = config
        self.seeds = [int(s) for s in seeds]
        self.n = len(self.seeds)
        self._experts = [make_expert(task) for _ in range(self.n)]
        self._batched = getattr(self._experts[0], "act_batch", None)
        self._goals: list[str] = []
        self._noise_rngs: list[np.random.Generator] = []
        self._noise: np.ndarray | None = None
        self._lag: list[np.ndarray] = []
        self._previous: np.ndarray | None = None
        self._motion = self.spec.motion_mask
        self._depth_idx = np.array(
            [self.spec.obs_fields.index(f) for f, _ in self.spec.depth_axis], dtype=np.int64
        )
        self._depth_dir = np.array([w for _, w in self.spec.depth_axis], dtype=np.float64)
        self.corruptor: Corruptor | None = None

    def reset(self, goals: list[str], obs: np.ndarray) -> None:
        """Start every episode: goal ``goals[i]``, first observation ``obs[i]``."""
        if len(goals) != self.n:
            raise PilotConfigError(f"{len(goals)} goals for {self.n} pilots")
        human = self.config.human
        # Independent streams per episode for the human noise and for the corruption.
        streams = [np.random.SeedSequence([s, 0x9117]).spawn(2) for s in self.seeds]
        self._noise_rngs = [np.random.default_rng(a) for a, _ in streams]
        corruption_seeds = [int(b.generate_state(1)[0]) for _, b in streams]
        # A third stream for pauses, misjudged positions and mistakes, so the streams above (and
        # the pilots without these behaviours) stay as they were.
        self._habit_rngs = [np.random.default_rng([s, 0x9118]) for s in self.seeds]
        self.true_goals = list(goals)
        self._goals, self._notice_frame = [], np.full(self.n, -1, dtype=np.int64)
        dt = self.spec.control_dt
        for i, (goal, rng) in enumerate(zip(goals, self._habit_rngs, strict=True)):
            obj, place = self.spec.goal_parts(goal)
            wrong_obj = obj is not None and rng.random() < human.wrong_object_rate
            wrong_place = place is not None and rng.random() < human.wrong_place_rate
            notice = rng.exponential(human.notice_s)
            first = goal
            if wrong_obj or wrong_place:
                first = self._mistaken(goal, wrong_obj, wrong_place, rng)
            if first != goal:
                # act() counts frames from 1 and switches before acting: the mistaken goal
                # drives the first max(1, notice / dt) frames
                self._notice_frame[i] = 1 + max(1, int(round(notice / dt)))
            self._goals.append(first)
        self._frame = 0
        self._pause_left = np.zeros(self.n, dtype=np.int64)
        self._error = np.zeros(self.n)
        if human.depth_error > 0 and self._depth_idx.size:
            self._error = np.array(
                [rng.standard_normal() * human.depth_error for rng in self._habit_rngs]
            )
        perceived = self._perceive(obs)
        for expert, goal, o in zip(self._experts, self._goals, perceived, strict=True):
            expert.reset(goal, o)
        self._noise = None
        self._lag = []
        self._previous = None
        dim = self._expert_actions(perceived).shape[1]
        self._dim = dim
        self.corruptor = Corruptor(self.config.corruption, dim, corruption_seeds)

    def _mistaken(
        self, goal: str, wrong_obj: bool, wrong_place: bool, rng: np.random.Generator
    ) -> str:
        obj, place = self.spec.goal_parts(goal)
        parts = [self.spec.goal_parts(g) for g in self.spec.goals]
        objects = sorted({o for o, _ in parts if o is not None and o != obj})
        places = sorted({p for _, p in parts if p is not None and p != place})
        new_obj = objects[rng.integers(len(objects))] if wrong_obj and objects else None
        new_place = places[rng.integers(len(places))] if wrong_place and places else None
        return self.spec.goal_with(goal, new_obj, new_place)

    def _perceive(self, obs: np.ndarray) -> np.ndarray:
        """What the pilots see: ``obs`` with each one's depth error along the line of sight."""
        if not self._depth_idx.size or not self._error.any():
            return obs
        seen = np.array(obs, dtype=np.float64, copy=True)
        seen[:, self._depth_idx] += self._error[:, None] * self._depth_dir[None, :]
        return seen

    def _advance_habits(self, obs: np.ndarray) -> None:
        """One frame of the slow processes: the depth error drifts, mistakes get noticed."""
        human = self.config.human
        dt = self.spec.control_dt
        if human.depth_error > 0 and self._depth_idx.size:
            a = math.exp(-dt / human.depth_error_s)
            shocks = np.array([r.standard_normal() for r in self._habit_rngs])
            self._error = a * self._error + math.sqrt(1 - a * a) * human.depth_error * shocks
        for i in np.flatnonzero(self._notice_frame == self._frame):
            self._goals[i] = self.true_goals[i]
            self._experts[i].reset(self._goals[i], self._perceive(obs)[i])

    def _pausing(self) -> np.ndarray:
        """Which pilots rest their hands this frame (a pause starts, or goes on)."""
        human = self.config.human
        if human.pause_rate <= 0:
            return np.zeros(self.n, dtype=bool)
        dt = self.spec.control_dt
        p_start = 1.0 - math.exp(-human.pause_rate * dt)
        for i, rng in enumerate(self._habit_rngs):
            if self._pause_left[i] > 0:
                self._pause_left[i] -= 1
            elif rng.random() < p_start:
                self._pause_left[i] = max(1, int(round(rng.exponential(human.pause_s) / dt)))
        return self._pause_left > 0

    def _expert_actions(self, obs: np.ndarray) -> np.ndarray:
        if self._batched is not None:
            return np.asarray(self._batched(obs, self._goals), dtype=np.float64)
        return np.stack([e.act(o) for e, o in zip(self._experts, obs, strict=True)])

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(raw, corrupted) actions for this frame."""
        if self.corruptor is None:
            raise RuntimeError("SurrogatePilots.act called before reset")
        human = self.config.human
        self._frame += 1
        self._advance_habits(obs)
        intended = self._expert_actions(self._perceive(obs))
        self._lag.append(intended)
        if len(self._lag) > human.lag_frames + 1:
            self._lag.pop(0)
        intent = self._lag[0]
        previous = intent if self._previous is None else self._previous
        self._previous = intent
        command = intent + human.overshoot * (intent - previous)
        command = np.where(self._motion, command * human.gain, command)
        if human.deadband > 0:
            small = self._motion & (np.abs(command) < human.deadband)
            command = np.where(small, 0.0, command)
        if human.noise_std > 0:
            shocks = np.stack([rng.standard_normal(self._dim) for rng in self._noise_rngs])
            rho = human.noise_corr
            if self._noise is None:
                self._noise = shocks * human.noise_std
            else:
                self._noise = rho * self._noise + np.sqrt(1 - rho**2) * human.noise_std * shocks
            command = command + self._noise
        resting = self._pausing()
        if resting.any():
            command = np.where(resting[:, None], 0.0, command)
        raw = np.clip(command, -1.0, 1.0)
        return raw, np.clip(self.corruptor(raw), -1.0, 1.0)
