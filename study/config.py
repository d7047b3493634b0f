"""A study's configuration as validated data, loadable from TOML or JSON.

Every field except ``task`` has a default taken from the paper, so a file holding only
``task = "block-choice"`` (and perhaps ``trials_per_condition = 2``) is a complete study:
three conditions — No Copilot; State-Based; DiSCo, both at the task's copilot preset (the task
registry, :mod:`sim.tasks`) — in a randomized interleaved order, the paper's corruption, the
task's time limit, Ease / Control / Effect and the NASA-TLX items after every trial, a
five-minute No Copilot practice and Appendix B's demographics form.

Invalid input raises :class:`~study.errors.StudyConfigError` whose message names the field
(``conditions[1].gamma: ...``). A study stores :meth:`StudyConfig.resolved` — defaults that
depend on the task (time limit, goals, every copilot parameter a condition leaves out) and the
random seed filled in — as its snapshot.
"""

from __future__ import annotations

import json
import re
import secrets
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from core.kinds import COPILOT_KINDS, INPUT_DEVICES, CopilotKind, InputDevice, Seeding
from sim.tasks import TASK_NAMES, task_spec
from study.corruption import CorruptionConfig, CorruptionKind
from study.errors import StudyConfigError
from study.questionnaires import FormField, default_demographics

OrderScheme = Literal["randomized-interleaved", "latin-square", "blocked"]
ORDER_SCHEMES: tuple[str, ...] = get_args(OrderScheme)

# Which copilot parameters apply to which kind. Parameters that do not apply must be left out
# (they are stored as null); those that apply and are left out get the task's preset when the
# study is resolved (:func:`task_preset`).
_PARAMS: dict[str, tuple[str, ...]] = {
    "none": (),
    "state-based": ("gamma", "checkpoint", "checkpoint_sha256"),
    "disco": (
        "gamma", "rho", "beta", "seeding", "replan_interval", "checkpoint", "checkpoint_sha256"
    ),
}  # fmt: skip
_FILE_PARAMS = ("checkpoint", "checkpoint_sha256")  # which file, not how the copilot acts
_ALL_PARAMS: tuple[str, ...] = _PARAMS["disco"]
assert set(_PARAMS) == set(COPILOT_KINDS)


def task_preset(task: str, copilot: str) -> dict[str, Any]:
    """The copilot parameters a condition of ``copilot`` on ``task`` gets when it leaves them
    out: the task's preset (:class:`sim.tasks.TaskSpec` ``disco`` / ``state_based_gamma``).
    ``replan_interval`` stays None (the copilot's real-time preset) and is not listed."""
    spec = task_spec(task)
    if copilot == "disco":
        return spec.disco.as_dict()
    if copilot == "state-based":
        return {"gamma": spec.state_based_gamma}
    return {}


class ConditionConfig(BaseModel):
    """One experimental condition: a label the experimenter reads and a copilot with parameters.

    ``copilot`` picks who acts: the participant alone (``none``), the State-Based Copilot
    (``state-based``) or DiSCo (``disco``). A parameter left out takes the task's preset when
    the study is resolved (:meth:`StudyConfig.resolved`), so a condition needs only its label
    and copilot; a parameter that does not apply to the copilot (``rho`` for ``state-based``,
    anything for ``none``) is an error. Each condition is one table of the ``[[conditions]]``
    array.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    label: str = Field(min_length=1, max_length=80)
    """The condition's name in the admin pages and the exported tables (the participant never
    sees it); unique within the study."""
    copilot: CopilotKind = "none"
    """``none``: the (corrupted) input drives the robot; ``state-based``: the State-Based
    Copilot, one partially diffused action per frame; ``disco``: DiSCo, a partially diffused
    action sequence with the past inputs inpainted."""
    gamma: float | None = Field(default=None, ge=0.0, le=1.0)
    """Diffusion ratio γ in [0, 1] (``state-based``, ``disco``): how much of the reverse
    diffusion runs from the noised input, 0 keeping the input and 1 sampling the policy alone."""
    rho: float | None = Field(default=None, ge=0.0, le=1.0)
    """Inpainting ratio ρ in [0, 1] (``disco``): the share of those diffusion steps at which
    the past inputs are inpainted into the plan, 0 none and 1 all."""
    beta: float | None = Field(default=None, ge=0.0, le=1.0)
    """Blending ratio β in [0, 1] (``disco``): the robot executes β · input + (1 − β) · plan,
    so 0 executes the plan and 1 the input alone."""
    seeding: Seeding | None = None
    """How a DiSCo plan is seeded (``disco``): ``user`` (user-centric anchoring: the recent
    inputs, the last one repeated) or ``hybrid`` (the recent inputs, then the previous plan)."""
    replan_interval: int | None = Field(default=None, ge=1)
    """Frames between DiSCo plan requests (``disco``): 1 plans every frame."""
    checkpoint: str | None = Field(default=None, min_length=1)
    """The policy file (``state-based``, ``disco``): ``"registry:NAME"`` names a registered
    checkpoint (``disco checkpoints list``; DiSCo needs a diffusion one, State-Based a
    state-based one, of the study's task), stored as its file's path with its SHA-256.
    Otherwise a path, which must lie inside a checkpoint folder — the shipped
    ``policies/checkpoints/``, ``$DISCO_CHECKPOINT_DIR`` or the registry folder — once symbolic
    links and ``..`` are resolved; a study naming another file is refused. A relative path is
    resolved from the working directory of the ``disco`` process that runs the trials (``disco
    serve``, ``disco bots``), not from the config file's folder. Left out:
    ``<task>-diffusion.pt`` (DiSCo) or ``<task>-state-based.pt`` in ``$DISCO_CHECKPOINT_DIR``,
    else in the shipped ``policies/checkpoints/``."""
    checkpoint_sha256: str | None = Field(default=None, pattern=r"^[0-9a-f]{64}$")
    """The SHA-256 (64 lower-case hex digits) the checkpoint file must have (``state-based``,
    ``disco``): filled in when the study is stored if ``checkpoint`` is a registered one (by
    name or by its path); a trial whose file differs does not start. Left out (and not
    registered): not checked."""

    @model_validator(mode="before")
    @classmethod
    def _only_applicable_params(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        kind = data.get("copilot", "none")
        if kind not in _PARAMS:
            return data  # the Literal check reports it
        for name in _ALL_PARAMS:
            if name not in _PARAMS[kind] and data.get(name) is not None:
                raise ValueError(f"{name} does not apply to copilot {kind!r}")
        return data

    @field_validator("checkpoint")
    @classmethod
    def _registry_name(cls, checkpoint: str | None) -> str | None:
        from policies.checkpoint_paths import CHECKPOINT_NAME, registry_name

        name = registry_name(checkpoint)
        if name is not None and not CHECKPOINT_NAME.match(name):
            raise ValueError(
                f"registry:NAME needs a registered checkpoint's name (letters, digits, '.', "
                f"'_', '-'), got {checkpoint!r}"
            )
        return checkpoint

    def copilot_params(self) -> dict[str, Any]:
        """The parameters that apply to this copilot kind (without the checkpoint and its
        SHA-256); None where left out (the task's preset, filled in by
        :meth:`StudyConfig.resolved`)."""
        return {
            name: getattr(self, name) for name in _PARAMS[self.copilot] if name not in _FILE_PARAMS
        }

    def with_task_preset(self, task: str) -> ConditionConfig:
        """A copy with every parameter left out set to ``task``'s preset (:func:`task_preset`)."""
        preset = task_preset(task, self.copilot)
        update = {k: v for k, v in preset.items() if getattr(self, k) is None}
        return self.model_copy(update=update) if update else self


def _default_conditions() -> tuple[ConditionConfig, ...]:
    return (
        ConditionConfig(label="No Copilot", copilot="none"),
        ConditionConfig(label="State-Based Copilot", copilot="state-based"),
        ConditionConfig(label="DiSCo", copilot="disco"),
    )


class CorruptionSettings(BaseModel):
    """The corruption applied to every input (see :mod:`study.corruption`): a preset + overrides.

    Each frame the input is, in this order, delayed (with probability ``delay_prob`` the action
    of ``delay_frames`` frames earlier is used), has one element negated (with probability
    ``negate_prob``), and has element ``pedal_index`` zeroed (with probability
    ``pedal_zero_prob``). ``kind`` names the preset; any other field given overrides it.
    Practice trials are corrupted the same way.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    kind: CorruptionKind = "paper"
    """The preset: ``paper`` (delay and negation as in the paper), ``broken-pedal`` (the
    intersection's throttle zeroed often, nothing else) or ``none`` (the input as given)."""
    delay_frames: int | None = Field(default=None, ge=0, le=100)
    """How many frames a delayed input lags."""
    delay_prob: float | None = Field(default=None, ge=0.0, le=1.0)
    """Probability that a frame's input is the delayed one."""
    negate_prob: float | None = Field(default=None, ge=0.0, le=1.0)
    """Probability that one element of the input, chosen uniformly, is negated."""
    pedal_index: int | None = Field(default=None, ge=0)
    """The action element the broken pedal zeroes (must exist in the task's action)."""
    pedal_zero_prob: float | None = Field(default=None, ge=0.0, le=1.0)
    """Probability that element ``pedal_index`` is zeroed."""

    def runtime(self) -> CorruptionConfig:
        """The :class:`CorruptionConfig` the runner uses."""
        overrides = {k: v for k, v in self.model_dump().items() if k != "kind" and v is not None}
        return CorruptionConfig.preset(self.kind, **overrides)


class QuestionnaireSchedule(BaseModel):
    """When each instrument is asked. ``every-block``: after the last trial of each condition
    block (only meaningful, and only allowed, with the ``blocked`` order scheme). Practice trials
    have no questionnaire; the wording of every item is fixed in :mod:`study.questionnaires`."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    ease_control_effect: Literal["every-trial", "never"] = "every-trial"
    """The paper's Ease, Control and Effect items (1–5), asked after each main trial or never."""
    nasa_tlx: Literal["every-trial", "every-block", "never"] = "every-trial"
    """The five NASA-TLX-based items (1–7; Frustration with reversed anchors): after each main
    trial, after each condition block (``order_scheme = "blocked"`` only), or never."""


class PracticeConfig(BaseModel):
    """The practice period before the main trials (the paper gave 5 minutes). Practice trials
    are stored flagged as practice, have no questionnaire and are left out of exports unless
    asked for.

    Practice time is the simulated time of finished practice trials, so it means the same for a
    live participant and a fast bot. ``duration_s = 0`` skips practice.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    duration_s: float = Field(default=300.0, ge=0.0, le=3600.0)
    """Seconds of practice: practice trials run until their summed trial time reaches this (the
    trial that crosses it finishes); 0 skips practice."""
    condition: ConditionConfig = Field(
        default_factory=lambda: ConditionConfig(label="Practice", copilot="none")
    )
    """The condition practice trials run under (a ``[practice.condition]`` table); its label
    must differ from every main condition's."""


class ConsentConfig(BaseModel):
    """The consent text shown first; its version is stored with the participant's consent.

    Replace the text with the one your ethics board approved and bump ``version`` whenever it
    changes, so each stored consent says which text was agreed to.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    text: str = (
        "You are invited to take part in a study of shared control of a simulated robot. "
        "You will control the robot with an input device while a software assistant may help. "
        "Taking part is voluntary: you may withdraw at any time with the 'Withdraw from the "
        "study' link at the bottom of every page, and your data is then deleted. Your answers "
        "are stored under a code, not your name."
    )
    """The consent text the participant reads and agrees to before anything else."""
    version: str = "1"
    """A version name for ``text``, stored with each consent."""
    withdrawal: Literal["delete", "keep"] = "delete"
    """What withdrawing does (the participant's "Withdraw from the study" link on every page,
    or ``disco participant withdraw``): ``delete`` removes the participant's session, trials,
    trajectories and answers (the participant row stays, marked withdrawn, so their link says
    so); ``keep`` ends the session and keeps its rows, marked withdrawn. Either way exports and
    analyses leave the participant out. ``text`` must tell participants which it is (the
    default text says their data is deleted)."""


_PARAM_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_.-]{0,63}$")
_COMPLETION_CODE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
_LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")
MAX_URL_LENGTH = 2000


def _check_redirect_url(url: str | None) -> str | None:
    """``url`` if it is an absolute https URL (http only to this machine), else ValueError."""
    if url is None:
        return None
    from urllib.parse import urlsplit

    if len(url) > MAX_URL_LENGTH or any(c.isspace() or not c.isprintable() for c in url):
        raise ValueError(f"must be a URL of at most {MAX_URL_LENGTH} characters, no spaces")
    try:
        parts = urlsplit(url)
        host = parts.hostname
    except ValueError as exc:
        raise ValueError(f"not a URL: {exc}") from None
    if not host:
        raise ValueError("needs an absolute URL with a host")
    if parts.scheme != "https" and not (parts.scheme == "http" and host in _LOCAL_HOSTS):
        raise ValueError("must be an https:// URL (http:// only for localhost)")
    return url


class RecruitmentConfig(BaseModel):
    """Online recruitment: an open study link, the completion and screen-out redirects.

    With ``open_link = true`` the study gets an unguessable link ``/s/SLUG`` (``disco study
    create`` prints its path as ``open_link``; the admin study page shows the full URL). Each
    visit makes or finds a participant and sends them on to their own ``/p/...`` page. On
    Prolific (the example the fields name; any platform's parameter names work) the study URL
    is ``https://HOST/s/SLUG`` followed by
    ``?PROLIFIC_PID={{%PROLIFIC_PID%}}&STUDY_ID={{%STUDY_ID%}}&SESSION_ID={{%SESSION_ID%}}``,
    with ``participant_id_param = "PROLIFIC_PID"``, ``store_params =
    ["STUDY_ID", "SESSION_ID"]`` and ``completion_url =
    "https://app.prolific.com/submissions/complete"`` with ``completion_code`` set to the
    study's completion code. The redirects apply to the participants who came through the link;
    a participant made on the admin page (a lab session) keeps the plain end page.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    open_link: bool = False
    """Give the study an open link (``/s/SLUG``) that creates a participant per visitor."""
    participant_id_param: str | None = None
    """The URL parameter holding the platform's participant id (Prolific: ``PROLIFIC_PID``):
    the link then requires it (400 without it) and the same id always returns the same
    participant and session. Left out: each new visitor gets a new participant, kept by a
    cookie and by their ``/p/...`` address, so a refresh or a second visit finds it again."""
    store_params: tuple[str, ...] = ()
    """Further URL parameters stored with the participant when present (Prolific:
    ``["STUDY_ID", "SESSION_ID"]``), exported in the participants table."""
    max_participants: int | None = Field(default=None, ge=1, le=100_000)
    """The most participants the link admits: it counts the participants who came through the
    link and have not withdrawn (a deleted one frees their place); once reached the link shows
    "this study is full" to new visitors, while those already in keep their place. Left out: no
    cap."""
    completion_url: str | None = None
    """Where the end page sends a participant who finished every trial (https; http only for
    localhost). ``{code}`` in it is replaced by ``completion_code``; without ``{code}``,
    ``cc=CODE`` is appended as a query parameter (Prolific's form:
    ``https://app.prolific.com/submissions/complete?cc=CODE``). The end page shows the code and
    a button to the URL and goes there by itself after a few seconds, once the last answer is
    stored."""
    completion_code: str | None = None
    """The completion code (letters, digits, ``_``, ``-``; up to 64), shown on the end page and
    put into ``completion_url``."""
    screenout_url: str | None = None
    """Where a participant who declined consent, or failed the pre-study check (a session ended
    as ``screened out: ...``), is sent (https; http only for localhost), used as given (put a
    platform's screen-out code in it). Left out: the plain end page."""

    @field_validator("participant_id_param")
    @classmethod
    def _id_param(cls, name: str | None) -> str | None:
        if name is not None and not _PARAM_NAME.match(name):
            raise ValueError(
                "must be a URL parameter name (a letter or _, then letters, digits, _ . -; "
                "up to 64)"
            )
        return name

    @field_validator("store_params")
    @classmethod
    def _params(cls, names: tuple[str, ...]) -> tuple[str, ...]:
        bad = [n for n in names if not _PARAM_NAME.match(n)]
        if bad:
            raise ValueError(f"not URL parameter names: {bad}")
        if len(set(names)) != len(names) or len(names) > 20:
            raise ValueError("at most 20 parameters, no duplicates")
        return names

    @field_validator("completion_url", "screenout_url")
    @classmethod
    def _urls(cls, url: str | None) -> str | None:
        return _check_redirect_url(url)

    @field_validator("completion_code")
    @classmethod
    def _code(cls, code: str | None) -> str | None:
        if code is not None and not _COMPLETION_CODE.match(code):
            raise ValueError("must be 1-64 letters, digits, _ or -")
        return code

    @model_validator(mode="after")
    def _consistent(self) -> RecruitmentConfig:
        if self.participant_id_param is not None and self.participant_id_param in self.store_params:
            raise ValueError("store_params must not repeat participant_id_param")
        url = self.completion_url
        if url is not None and "{code}" in url and self.completion_code is None:
            raise ValueError("completion_url has {code} but completion_code is not given")
        rest = (url or "").replace("{code}", "")
        if "{" in rest or "}" in rest:
            raise ValueError("completion_url may hold no braces other than {code}")
        return self

    def completion_target(self) -> str | None:
        """The URL the end page sends a finished participant to (None: none configured)."""
        url, code = self.completion_url, self.completion_code
        if url is None:
            return None
        if "{code}" in url:
            return url.replace("{code}", code or "")
        if code is None:
            return url
        from urllib.parse import quote

        sep = "&" if "?" in url else "?"
        return f"{url}{sep}cc={quote(code)}"


class CheckConfig(BaseModel):
    """The pre-study check: a page after the demographics, before practice, that measures the
    participant's setup and lets them on only when it is good enough (see the experimenter
    guide, "The pre-study check and network quality").

    The server measures the input channel's round trip itself (it pings the page); the secure
    context, the device and the frame rate are what the page reports. Every attempt is stored
    in the session (``check_result``) and the event log. Off by default: a study's stored
    config has no ``[check]`` table when it was created before the check existed, and turning
    it on adds a step to every new session. Turn it on for participants who are not at the
    server's own machine.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    enabled: bool = False
    """Whether sessions go through the check (after the demographics, before practice)."""
    require_secure_context: bool = True
    """The page must be a secure context (https, or the server's own machine): browsers give a
    page the Gamepad API and WebHID only there."""
    require_device: bool = True
    """A device of ``devices`` must be detected and moved (a stick, a SpaceMouse cap or a
    control key) during the check."""
    devices: tuple[InputDevice, ...] = INPUT_DEVICES  # type: ignore[assignment]
    """The devices that pass ``require_device``: ``gamepad``, ``spacemouse``, ``keyboard``."""
    min_frame_rate_hz: float = Field(default=30.0, ge=0.0, le=240.0)
    """The fewest animation frames per second the page must draw (0: not checked)."""
    max_rtt_ms: float = Field(default=200.0, gt=0.0, le=10_000.0)
    """The largest 95th percentile of the input channel's round trips (the server's own
    measurement, over the page's measuring time)."""
    max_clock_offset_ms: float | None = Field(default=None, gt=0.0)
    """The largest difference between the participant's clock and the server's; left out, the
    offset is only stored (late input frames are counted with it either way)."""
    measure_s: float = Field(default=5.0, ge=2.0, le=60.0)
    """Seconds the page measures its frame rate and the round trips before it reports."""
    on_failure: Literal["retry", "screen-out"] = "retry"
    """What a failed check does: ``retry`` shows what to fix and lets the participant try
    again (up to ``max_attempts``); ``screen-out`` ends the session at once (reason
    ``screened out: pre-study check failed (...)``)."""
    max_attempts: int = Field(default=3, ge=1, le=20)
    """Attempts before a participant who keeps failing is screened out."""

    @field_validator("devices")
    @classmethod
    def _some_devices(cls, devices: tuple[str, ...]) -> tuple[str, ...]:
        if not devices or len(set(devices)) != len(devices):
            raise ValueError(f"devices: give one or more distinct devices, got {list(devices)}")
        return devices


class ViewConfig(BaseModel):
    """What the participant's 3-D view shows and how often it moves. Depth cues change what
    the participant sees of the task, so they are part of the study (stored with it); neither
    field changes the simulation or the recorded trajectory."""

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    depth_cues: bool = True
    """The arm's tasks: mark the point under the gripper (a dark disc with a light rim on the
    first surface below it: the table, or the top of a block, the cabinet or a drawer,
    following the gripper's x and y) and a line dropping from the gripper to it, so its height
    above that surface can be judged. The intersection has no such cue."""
    update_hz: float = Field(default=40.0, ge=10.0, le=60.0)
    """How often the view moves, per second: each 10 Hz control frame sends
    ``round(update_hz × 0.1 s)`` pose batches (the arm's intermediate physics states, the car's
    pose interpolated between frames), shown spread over the period; 10 shows only each
    frame's end."""

    def display_steps(self, control_dt: float) -> int:
        """Pose batches per control frame of ``control_dt`` seconds (at least 1)."""
        return max(1, int(round(self.update_hz * control_dt)))


class StudyConfig(BaseModel):
    """A whole study: the top level of the config file. Only ``task`` is required.

    Each participant's session runs consent → demographics → (the pre-study check, when
    ``check.enabled``) → practice → instructions → the main trials, each followed by its
    questionnaire. Every condition gets ``trials_per_condition``
    main trials, their goals balanced over the task's goals, in the order ``order_scheme``
    gives. A study stores this config with the task-dependent defaults filled in; after the
    first session only ``name`` may change.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, use_attribute_docstrings=True)

    task: str
    """The task every trial runs: ``intersection``, ``block-choice`` or ``drawers``."""
    name: str = ""
    """The study's name in the admin pages and exports."""
    conditions: tuple[ConditionConfig, ...] = Field(default_factory=_default_conditions)
    """The experimental conditions, 1 to 12 (``[[conditions]]`` tables)."""
    trials_per_condition: int = Field(default=4, ge=1, le=200)
    """Main trials per condition and participant; a multiple of the number of goals meets each
    goal equally often in every condition."""
    time_limit_s: float | None = Field(default=None, gt=0.0, le=3600.0)
    """Seconds before a trial times out (unsuccessful)."""
    goals: tuple[str, ...] | None = Field(default=None, min_length=1)
    """The goals trials are drawn from (a subset of the task's goals, no duplicates)."""
    corruption: CorruptionSettings = Field(default_factory=CorruptionSettings)
    """The corruption applied to every input (a ``[corruption]`` table)."""
    order_scheme: OrderScheme = "randomized-interleaved"
    """The condition order: ``randomized-interleaved`` (rounds holding every condition once, each
    round freshly shuffled), ``latin-square`` (rounds following a balanced Latin square row,
    counterbalanced across participants) or ``blocked`` (all trials of a condition in a row,
    block order from a balanced Latin square)."""
    rerun_aborted: Literal["end-of-round", "end-of-session", "never"] = "end-of-round"
    """Where an aborted main trial (experimenter abort, disconnect, crash) is re-run: at the end
    of its round (or block), at the end of the session, or never."""
    max_attempts: int = Field(default=3, ge=1, le=10)
    """The most attempts one planned trial gets, the first included."""
    questionnaires: QuestionnaireSchedule = Field(default_factory=QuestionnaireSchedule)
    """When each questionnaire is asked (a ``[questionnaires]`` table)."""
    practice: PracticeConfig = Field(default_factory=PracticeConfig)
    """The practice before the main trials (a ``[practice]`` table)."""
    demographics: tuple[FormField, ...] = Field(default_factory=default_demographics)
    """The demographics form's fields (``[[demographics]]`` tables); giving any replaces the
    whole default form."""
    consent: ConsentConfig = Field(default_factory=ConsentConfig)
    """The consent page (a ``[consent]`` table)."""
    recruitment: RecruitmentConfig = Field(default_factory=RecruitmentConfig)
    """Online recruitment: the open link and the redirects (a ``[recruitment]`` table)."""
    check: CheckConfig = Field(default_factory=CheckConfig)
    """The pre-study check of the participant's browser, device and network (a ``[check]``
    table)."""
    instructions: str | None = None
    """The instructions page's text, paragraphs separated by blank lines; left out: a generic
    text naming the number of trials. The controls and a device check are always shown."""
    view: ViewConfig = Field(default_factory=ViewConfig)
    """The participant's 3-D view: depth cues and update rate (a ``[view]`` table)."""
    seed: int | None = Field(default=None, ge=0, lt=2**63)
    """The study's random seed, from which each participant's order, goals and trial scenes are
    derived; give one to make a study reproducible."""

    @field_validator("task")
    @classmethod
    def _known_task(cls, task: str) -> str:
        if task not in TASK_NAMES:
            raise ValueError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
        return task

    @field_validator("conditions")
    @classmethod
    def _some_conditions(
        cls, conditions: tuple[ConditionConfig, ...]
    ) -> tuple[ConditionConfig, ...]:
        if not 1 <= len(conditions) <= 12:
            raise ValueError(f"need 1 to 12 conditions, got {len(conditions)}")
        return conditions

    @model_validator(mode="after")
    def _consistent(self) -> StudyConfig:
        labels = [c.label for c in self.conditions]
        dupes = sorted({x for x in labels if labels.count(x) > 1})
        if dupes:
            raise ValueError(f"conditions: duplicate labels {dupes}")
        if self.practice.condition.label in labels:
            raise ValueError(
                f"practice.condition.label {self.practice.condition.label!r} is also the label "
                "of a main condition"
            )
        if self.questionnaires.nasa_tlx == "every-block" and self.order_scheme != "blocked":
            raise ValueError(
                "questionnaires.nasa_tlx = 'every-block' needs order_scheme = 'blocked' "
                f"(got {self.order_scheme!r}); use 'every-trial'"
            )
        names = [f.name for f in self.demographics]
        if len(set(names)) != len(names):
            raise ValueError(f"demographics: duplicate field names {names}")
        if self.goals is not None:
            if len(set(self.goals)) != len(self.goals):
                raise ValueError(f"goals: duplicates in {list(self.goals)}")
            known = task_facts(self.task)["goals"]
            bad = [g for g in self.goals if g not in known]
            if bad:
                raise ValueError(f"goals: {bad} are not goals of {self.task}; expected {known}")
        return self

    # -- construction -------------------------------------------------------------------

    @classmethod
    def parse(cls, data: dict[str, Any], source: str = "study config") -> StudyConfig:
        """Validate ``data``; raises :class:`StudyConfigError` naming each bad field."""
        if not isinstance(data, dict):
            raise StudyConfigError(f"invalid {source}: expected a table/object at the top level")
        try:
            return cls.model_validate(data)
        except ValidationError as exc:
            raise StudyConfigError(f"invalid {source}: {format_validation_error(exc)}") from None

    def resolved(self, roots: Sequence[Path] | None = None) -> StudyConfig:
        """A copy with the task-dependent defaults and the seed filled in (the stored snapshot):
        time limit, goals, and the task's copilot preset for every parameter a condition (or the
        practice condition) leaves out. ``roots``: the checkpoint folders (default:
        :func:`policies.checkpoint_paths.checkpoint_roots`); a ``registry:NAME`` checkpoint is
        left as it is (:func:`study.registry_configs.resolve_study_checkpoints` replaces it with the
        database at hand)."""
        facts = task_facts(self.task)
        update: dict[str, Any] = {
            "conditions": tuple(c.with_task_preset(self.task) for c in self.conditions),
            "practice": self.practice.model_copy(
                update={"condition": self.practice.condition.with_task_preset(self.task)}
            ),
        }
        if self.time_limit_s is None:
            update["time_limit_s"] = facts["time_limit_s"]
        if self.goals is None:
            update["goals"] = tuple(facts["goals"])
        if self.seed is None:
            update["seed"] = secrets.randbits(62)
        out = self.model_copy(update=update)
        problems = out.checkpoint_problems(roots)
        if problems:
            raise StudyConfigError("invalid study config: " + "; ".join(problems))
        try:
            from study.corruption import Corruptor

            Corruptor(out.corruption.runtime(), len(facts["action_fields"]), [0])
        except ValueError as exc:
            raise StudyConfigError(f"invalid study config: {exc}") from None
        return out

    def checkpoint_problems(self, roots: Sequence[Path] | None = None) -> list[str]:
        """``conditions[i].checkpoint: why`` for each given checkpoint path outside the
        checkpoint folders ``roots`` (default:
        :func:`policies.checkpoint_paths.checkpoint_roots`); nothing is said about the file
        itself, and a ``registry:NAME`` is no path (the database resolves it). A study is
        created only without any (:meth:`resolved` checks)."""
        from policies.checkpoint_paths import (
            CheckpointError,
            checkpoint_roots,
            confine_checkpoint,
            registry_name,
        )

        roots = checkpoint_roots() if roots is None else roots
        problems = []
        for where, cond in self.named_conditions():
            if cond.checkpoint is None or registry_name(cond.checkpoint) is not None:
                continue
            try:
                confine_checkpoint(cond.checkpoint, roots)
            except CheckpointError as exc:
                problems.append(f"{where}.checkpoint: {exc}")
        return problems

    def named_conditions(self) -> list[tuple[str, ConditionConfig]]:
        """``[("conditions[0]", c0), …, ("practice.condition", practice)]``: every condition
        with the field path an error message names it by."""
        named = [(f"conditions[{i}]", c) for i, c in enumerate(self.conditions)]
        named.append(("practice.condition", self.practice.condition))
        return named

    def with_conditions(
        self, change: Callable[[str, ConditionConfig], ConditionConfig]
    ) -> StudyConfig:
        """A copy with every condition (the practice one too) replaced by ``change(where, c)``
        (``where`` as in :meth:`named_conditions`)."""
        conditions = tuple(change(f"conditions[{i}]", c) for i, c in enumerate(self.conditions))
        practice = change("practice.condition", self.practice.condition)
        return self.model_copy(
            update={
                "conditions": conditions,
                "practice": self.practice.model_copy(update={"condition": practice}),
            }
        )

    def snapshot(self) -> dict[str, Any]:
        """JSON-ready dict of this config (store :meth:`resolved` 's)."""
        return self.model_dump(mode="json")


_BOUND_MESSAGES = {
    "greater_than_equal": ("ge", "≥"),
    "less_than_equal": ("le", "≤"),
    "greater_than": ("gt", ">"),
    "less_than": ("lt", "<"),
}


def format_validation_error(exc: ValidationError) -> str:
    """Pydantic's errors as ``field.path: message`` joined by ``; ``."""
    return "; ".join(validation_problems(exc))


def validation_problems(exc: ValidationError) -> list[str]:
    """Pydantic's errors, one ``field.path: message (got value)`` string each."""
    parts = []
    for err in exc.errors():
        loc = ""
        for piece in err["loc"]:
            if isinstance(piece, int):
                loc += f"[{piece}]"
            else:
                loc += f".{piece}" if loc else str(piece)
        msg = str(err["msg"]).removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        elif err["type"] in _BOUND_MESSAGES and "ctx" in err:
            key, sign = _BOUND_MESSAGES[err["type"]]
            bound = err["ctx"][key]
            if isinstance(bound, float) and bound.is_integer():
                bound = int(bound)
            msg = f"must be {sign} {bound}"
        shown = f"{loc}: {msg}" if loc else msg
        if "input" in err and err["type"] not in ("missing", "extra_forbidden") and loc:
            value = err["input"]
            if not isinstance(value, dict | list):
                shown += f" (got {value!r})"
        parts.append(shown)
    return parts


def load_study_config(path: str | Path) -> StudyConfig:
    """Read a study config from a ``.toml`` or ``.json`` file."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise StudyConfigError(f"cannot read study config {p}: {exc.strerror}") from None
    suffix = p.suffix.lower()
    try:
        if suffix == ".toml":
            data = tomllib.loads(text)
        elif suffix == ".json":
            data = json.loads(text)
        else:
            raise StudyConfigError(f"study config {p} must end in .toml or .json")
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise StudyConfigError(f"cannot parse study config {p}: {exc}") from None
    return StudyConfig.parse(data, source=f"study config {p}")


def task_facts(task: str) -> dict[str, Any]:
    """The facts about ``task`` a study stores (goals, fields, time limit, control period)."""
    from sim.tasks import task_spec

    spec = task_spec(task)
    return {
        "goals": list(spec.goals),
        "obs_fields": list(spec.obs_fields),
        "action_fields": list(spec.action_fields),
        "time_limit_s": float(spec.time_limit_s),
        "control_dt": float(spec.control_dt),
    }
