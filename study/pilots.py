"""Surrogate pilots: simulated humans that drive the tasks for evaluation and for bots.

A surrogate pilot is the task's goal-conditioned scripted expert, made human-like by
:class:`HumanModel` (reaction lag, temporally correlated noise, overshoot), and then corrupted by
the one corruption model (:mod:`study.corruption`) exactly as a participant's input would be.

Pilot kinds (the ``--pilot`` flag): ``clean`` — the expert alone, no imperfection, no corruption;
``corrupted`` — imperfect human + the paper's corruption; ``broken-pedal`` — imperfect human +
the broken pedal. Each pilot holds a batch of N episodes; per-episode seeds make a batch behave
exactly like N single episodes with the same seeds.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from core.kinds import PILOT_KINDS, PilotKind
from sim.tasks import make_expert, task_spec
from study.corruption import CorruptionConfig, Corruptor


class PilotConfigError(ValueError):
    """An unknown pilot kind or an out-of-range human-model parameter."""


@dataclass(frozen=True)
class HumanModel:
    """Human-like imperfection layered on the expert.

    ``lag_frames``: the pilot acts on what the expert would have done this many frames ago
    (reaction time). ``gain``: how hard the pilot pushes the motion axes relative to the expert
    (people drive a laggy robot gently; the gripper axis is exempt — it is a button).
    ``overshoot``: over-reaction to changes of the intended command, ``c_t = e_t + overshoot ·
    (e_t − e_{t−1})`` (0 = none). ``noise_std`` / ``noise_corr``: an AR(1) noise process added
    to every axis, ``noise_corr`` being its per-frame correlation.
    """

    lag_frames: int = 1
    gain: float = 1.0
    overshoot: float = 0.5
    noise_std: float = 0.05
    noise_corr: float = 0.8

    def __post_init__(self) -> None:
        if self.lag_frames < 0:
            raise PilotConfigError(f"human.lag_frames must be >= 0, got {self.lag_frames}")
        if self.noise_std < 0:
            raise PilotConfigError(f"human.noise_std must be >= 0, got {self.noise_std}")
        if not 0.0 <= self.noise_corr < 1.0:
            raise PilotConfigError(f"human.noise_corr must be in [0, 1), got {self.noise_corr}")
        if self.overshoot < 0:
            raise PilotConfigError(f"human.overshoot must be >= 0, got {self.overshoot}")
        if self.gain <= 0:
            raise PilotConfigError(f"human.gain must be > 0, got {self.gain}")

    @classmethod
    def perfect(cls) -> HumanModel:
        return cls(lag_frames=0, gain=1.0, overshoot=0.0, noise_std=0.0, noise_corr=0.0)

    @classmethod
    def for_task(cls, task: str) -> HumanModel:
        """The default imperfect human for ``task``: its gain is the task's ``pilot_gain``
        (:class:`sim.tasks.TaskSpec`)."""
        return cls(gain=task_spec(task).pilot_gain)


@dataclass(frozen=True)
class PilotConfig:
    """Which surrogate pilot, with its human model and corruption (stored with every result)."""

    kind: PilotKind = "corrupted"
    human: HumanModel = field(default_factory=HumanModel)
    corruption: CorruptionConfig = field(default_factory=CorruptionConfig)

    @classmethod
    def named(cls, kind: str, task: str = "intersection") -> PilotConfig:
        """The pilot behind ``--pilot KIND`` for ``task``."""
        if kind == "clean":
            return cls("clean", HumanModel.perfect(), CorruptionConfig.preset("none"))
        human = HumanModel.for_task(task)
        if kind == "corrupted":
            return cls("corrupted", human, CorruptionConfig.preset("paper"))
        if kind == "broken-pedal":
            return cls("broken-pedal", human, CorruptionConfig.preset("broken-pedal"))
        raise PilotConfigError(f"unknown pilot {kind!r}; expected one of {list(PILOT_KINDS)}")

    def as_dict(self) -> dict:
        return asdict(self)


class SurrogatePilots:
    """N simulated participants driving N episodes of one task.

    Each frame, :meth:`act` returns both the *raw* action (what the simulated human pushed) and
    the *corrupted* one (what the copilot receives), shape ``(N, action_dim)``.
    """

    def __init__(self, task: str, config: PilotConfig, seeds: list[int] | np.ndarray):
        self.task = task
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
        fields = task_spec(task).action_fields
        self._motion = np.array([f != "dgripper" for f in fields])
        self.corruptor: Corruptor | None = None

    def reset(self, goals: list[str], obs: np.ndarray) -> None:
        """Start every episode: goal ``goals[i]``, first observation ``obs[i]``."""
        if len(goals) != self.n:
            raise PilotConfigError(f"{len(goals)} goals for {self.n} pilots")
        self._goals = list(goals)
        for expert, goal, o in zip(self._experts, goals, obs, strict=True):
            expert.reset(goal, o)
        # Independent streams per episode for the human noise and for the corruption.
        streams = [np.random.SeedSequence([s, 0x9117]).spawn(2) for s in self.seeds]
        self._noise_rngs = [np.random.default_rng(a) for a, _ in streams]
        corruption_seeds = [int(b.generate_state(1)[0]) for _, b in streams]
        self._noise = None
        self._lag = []
        self._previous = None
        dim = self._expert_actions(obs).shape[1]
        self._dim = dim
        self.corruptor = Corruptor(self.config.corruption, dim, corruption_seeds)

    def _expert_actions(self, obs: np.ndarray) -> np.ndarray:
        if self._batched is not None:
            return np.asarray(self._batched(obs, self._goals), dtype=np.float64)
        return np.stack([e.act(o) for e, o in zip(self._experts, obs, strict=True)])

    def act(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(raw, corrupted) actions for this frame."""
        if self.corruptor is None:
            raise RuntimeError("SurrogatePilots.act called before reset")
        human = self.config.human
        intended = self._expert_actions(obs)
        self._lag.append(intended)
        if len(self._lag) > human.lag_frames + 1:
            self._lag.pop(0)
        intent = self._lag[0]
        previous = intent if self._previous is None else self._previous
        self._previous = intent
        command = intent + human.overshoot * (intent - previous)
        command = np.where(self._motion, command * human.gain, command)
        if human.noise_std > 0:
            shocks = np.stack([rng.standard_normal(self._dim) for rng in self._noise_rngs])
            rho = human.noise_corr
            if self._noise is None:
                self._noise = shocks * human.noise_std
            else:
                self._noise = rho * self._noise + np.sqrt(1 - rho**2) * human.noise_std * shocks
            command = command + self._noise
        raw = np.clip(command, -1.0, 1.0)
        return raw, np.clip(self.corruptor(raw), -1.0, 1.0)
