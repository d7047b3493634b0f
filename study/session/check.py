"""The pre-study check's verdict: what the page reported and the server measured, against the
study's thresholds (:class:`study.config.CheckConfig`), and what to tell a participant who
fails.

The page reports the secure context, the device it saw move and its frame rate (the server
cannot see those, so they are taken as reported); the round trip and the clock offset are the
server's own measurement of the input channel (:mod:`app.input.network`), never the page's.
:meth:`study.session.flow.Flow.submit_check` applies :func:`evaluate` and stores every attempt.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from core.kinds import InputDevice
from study.config import CheckConfig

MIN_RTT_SAMPLES = 4
"""Round trips the server must have measured during the check to judge the network."""
SCREENED_OUT = "screened out:"
"""How the ``end_reason`` of a screened-out session starts (the end page's screen-out redirect
keys on it)."""
SCREEN_OUT_PREFIX = f"{SCREENED_OUT} pre-study check failed"
"""How the ``end_reason`` of a session the pre-study check screened out starts."""


USER_AGENT_MAX = 400
"""The longest user-agent string a check report may carry (the page cuts it to this)."""


class CheckReport(BaseModel):
    """What the check page measured (strict: no coercion, no extra fields, finite)."""

    model_config = ConfigDict(extra="forbid", strict=True, allow_inf_nan=False, frozen=True)

    secure_context: bool
    device: InputDevice | None
    moved: bool
    frame_rate_hz: float = Field(ge=0.0, le=1000.0)
    measured_s: float = Field(ge=0.0, le=600.0)
    user_agent: str = Field(default="", max_length=USER_AGENT_MAX)


@dataclass(frozen=True)
class CheckNetwork:
    """The server's measurement of the input channel during the check."""

    rtt_p50_ms: float | None
    rtt_p95_ms: float | None
    rtt_samples: int
    clock_offset_ms: float | None


@dataclass(frozen=True)
class Failure:
    """One failed requirement: a short code (stored, and named in a screen-out reason) and what
    the participant should do about it."""

    code: str
    message: str


@dataclass(frozen=True)
class CheckOutcome:
    """What one attempt came to (:meth:`study.session.flow.Flow.submit_check`)."""

    passed: bool
    failures: tuple[Failure, ...]
    attempt: int  # 1, 2, ...
    attempts_left: int
    screened_out: bool
    state: str  # the session's step after it


def _devices_text(devices: tuple[str, ...]) -> str:
    names = {"gamepad": "gamepad", "spacemouse": "SpaceMouse", "keyboard": "keyboard"}
    words = [names[d] for d in devices]
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def evaluate(cfg: CheckConfig, report: CheckReport, network: CheckNetwork) -> list[Failure]:
    """The requirements ``report`` and ``network`` fail (empty: the check passed)."""
    out: list[Failure] = []
    if cfg.require_secure_context and not report.secure_context:
        out.append(
            Failure(
                "secure-context",
                "This page is not secure, so your browser hides gamepads and SpaceMice from it. "
                "Open the study link exactly as you were given it (it starts with https://), "
                "in Chrome or Edge.",
            )
        )
    if cfg.require_device and not (report.moved and report.device in cfg.devices):
        wanted = _devices_text(cfg.devices)
        keys = " or hold a control key" if "keyboard" in cfg.devices else ""
        seen = (
            f" (we saw only: {report.device})" if report.device not in (None, *cfg.devices) else ""
        )
        out.append(
            Failure(
                "device",
                f"No {wanted} was seen moving{seen}. Connect your device, press one of its "
                f"buttons, then move a stick{keys} while the check runs.",
            )
        )
    if cfg.min_frame_rate_hz > 0 and report.frame_rate_hz < cfg.min_frame_rate_hz:
        out.append(
            Failure(
                "frame-rate",
                f"Your browser drew {report.frame_rate_hz:.0f} frames per second; the study "
                f"needs at least {cfg.min_frame_rate_hz:.0f}. Close other tabs and programs, "
                "keep this window in front (a laptop: plug in its charger), and try again.",
            )
        )
    if network.rtt_samples < MIN_RTT_SAMPLES or network.rtt_p95_ms is None:
        out.append(
            Failure(
                "network",
                "Your connection to the study server could not be measured "
                f"({network.rtt_samples} answers). Keep this page open and in front while "
                "the check runs, and try again.",
            )
        )
    elif network.rtt_p95_ms > cfg.max_rtt_ms:
        out.append(
            Failure(
                "network",
                f"Your connection's round trip to the study server is {network.rtt_p95_ms:.0f} "
                f"ms (at its slowest); the study needs at most {cfg.max_rtt_ms:.0f} ms. Use a "
                "cable or sit closer to the Wi-Fi router, pause downloads and video calls, "
                "and try again.",
            )
        )
    offset = network.clock_offset_ms
    limit = cfg.max_clock_offset_ms
    if limit is not None and (offset is None or not math.isfinite(offset) or abs(offset) > limit):
        told = "could not be measured" if offset is None else f"is {abs(offset):.0f} ms off"
        out.append(
            Failure(
                "clock",
                f"Your computer's clock {told} the server's (at most {limit:.0f} ms allowed). "
                "Turn on 'Set time automatically' in your computer's date settings, and try "
                "again.",
            )
        )
    return out


def screen_out_reason(failures: list[Failure]) -> str:
    """The ``end_reason`` of a session screened out by the check."""
    codes = ", ".join(dict.fromkeys(f.code for f in failures)) or "attempts used up"
    return f"{SCREEN_OUT_PREFIX} ({codes})"


def attempt_record(
    report: CheckReport,
    network: CheckNetwork,
    failures: list[Failure],
    at: str,
    synthetic: bool,
) -> dict[str, Any]:
    """One attempt as ``study_session.check_result["attempts"]`` stores it."""
    return {
        "at": at,
        "passed": not failures,
        "failures": [f.code for f in failures],
        "report": report.model_dump(),
        "network": asdict(network),
        "synthetic": synthetic,
    }


CHECK_EXPORT_COLUMNS: tuple[str, ...] = (
    "check_passed",
    "check_attempts",
    "check_failures",
    "check_device",
    "check_frame_rate_hz",
    "check_rtt_p50_ms",
    "check_rtt_p95_ms",
    "check_clock_offset_ms",
    "check_synthetic",
)
"""The participants export's columns for the check: whether it passed, how many attempts, and
the last attempt's failed checks (``;``-separated codes), device, frame rate, round trips and
clock offset (all empty for a session that had no check)."""


def check_summary(stored: dict[str, Any] | None) -> dict[str, Any]:
    """A session's ``check_result`` as :data:`CHECK_EXPORT_COLUMNS`."""
    attempts = list((stored or {}).get("attempts", []))
    if not attempts:
        return dict.fromkeys(CHECK_EXPORT_COLUMNS)
    last = attempts[-1]
    report, network = last.get("report", {}), last.get("network", {})
    return {
        "check_passed": bool((stored or {}).get("passed", False)),
        "check_attempts": len(attempts),
        "check_failures": ";".join(last.get("failures", [])),
        "check_device": report.get("device"),
        "check_frame_rate_hz": report.get("frame_rate_hz"),
        "check_rtt_p50_ms": network.get("rtt_p50_ms"),
        "check_rtt_p95_ms": network.get("rtt_p95_ms"),
        "check_clock_offset_ms": network.get("clock_offset_ms"),
        "check_synthetic": bool(last.get("synthetic", False)),
    }


def synthetic_check(cfg: CheckConfig) -> tuple[CheckReport, CheckNetwork]:
    """A passing check for a bot (stored flagged ``synthetic``, like its answers): a secure
    page, the first allowed device moved, and figures inside every threshold."""
    report = CheckReport(
        secure_context=True,
        device=cfg.devices[0],
        moved=True,
        frame_rate_hz=max(60.0, cfg.min_frame_rate_hz),
        measured_s=cfg.measure_s,
        user_agent="disco-bot",
    )
    network = CheckNetwork(
        rtt_p50_ms=cfg.max_rtt_ms / 4,
        rtt_p95_ms=cfg.max_rtt_ms / 2,
        rtt_samples=max(MIN_RTT_SAMPLES, int(2 * cfg.measure_s)),
        clock_offset_ms=0.0,
    )
    return report, network
