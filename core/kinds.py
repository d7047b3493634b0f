"""The named kinds shared by every layer, each defined once (a ``Literal`` and its tuple).

These are the kinds more than one layer names: the task registry (:mod:`sim.tasks`) stores a
seeding in each task's copilot preset, :mod:`policies.copilots` runs them and the study validates
them; the surrogate pilots are named by the study and by the CLI's help. Kinds only one package
uses stay there (corruptions: :mod:`study.corruption`; order schemes: :mod:`study.config`;
policy kinds and prediction types: :mod:`policies`).

The tuples are the ``Literal``'s arguments, so the two cannot drift apart; validate with the
tuple, annotate with the ``Literal``. This module imports nothing heavy: the study app's server
uses it without loading torch.
"""

from __future__ import annotations

from typing import Literal, get_args

#: The copilot of a condition: none, the State-Based Copilot, DiSCo.
CopilotKind = Literal["none", "state-based", "disco"]
COPILOT_KINDS: tuple[str, ...] = get_args(CopilotKind)

#: How DiSCo seeds a plan: user-centric anchoring, or the user's past and the previous plan.
Seeding = Literal["user", "hybrid"]
SEEDINGS: tuple[str, ...] = get_args(Seeding)

#: When a plan becomes available: after a fixed delay in frames, or when the worker finishes.
Clock = Literal["virtual", "wall"]
CLOCKS: tuple[str, ...] = get_args(Clock)

#: The surrogate pilots of the simulated evaluation (``--pilot``; :mod:`study.pilots`).
PilotKind = Literal["clean", "corrupted", "broken-pedal", "calibrated"]
PILOT_KINDS: tuple[str, ...] = get_args(PilotKind)

#: The participant's input device as the page sends it (:mod:`app.input.channel`) and as the
#: pre-study check accepts it (:class:`study.config.CheckConfig`).
InputDevice = Literal["gamepad", "spacemouse", "keyboard"]
INPUT_DEVICES: tuple[str, ...] = get_args(InputDevice)


def choices(kinds: tuple[str, ...], sep: str = " | ") -> str:
    """``"none | state-based | disco"``: the kinds as a help text lists them."""
    return sep.join(kinds)
