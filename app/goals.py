"""What the participant is asked to do, in words and colour, and how their device maps.

The copilot never sees the goal; the participant reads it here before each trial. Colours match
what the 3-D view draws: the intersection's goal exit is highlighted in the viewer's goal green;
the blocks, the bar and the speaker have their scene colours.
"""

from __future__ import annotations

from dataclasses import dataclass

from app.viewer.scene import GOAL_RGB
from sim.instructions import goal_phrase


@dataclass(frozen=True)
class GoalPrompt:
    """One sentence: ``before`` + ``word`` (shown in ``color``) + ``after``; ``plain`` is all
    of it as text (for titles and tests)."""

    before: str
    word: str
    after: str
    color: str  # CSS colour of ``word``
    detail: str = ""

    @property
    def plain(self) -> str:
        return f"{self.before}{self.word}{self.after}"


def _hex(rgb: tuple[int, int, int]) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


GREEN = _hex(GOAL_RGB)
RED = "#d91f1f"
BLUE = "#1f4ce0"
BAR = "#d49a10"  # the bar's amber (0.93, 0.7, 0.2), a little darker to read on white
SPEAKER = "#26262e"


def goal_prompt(task: str, goal: str) -> GoalPrompt:
    """The instruction for ``goal`` of ``task`` (the words: :mod:`sim.instructions`); an
    unknown pair gets a neutral sentence."""
    phrase = goal_phrase(task, goal)
    if phrase is None:
        return GoalPrompt("Goal: ", goal, "", "inherit")
    before, word, after = phrase
    if task == "intersection":
        return GoalPrompt(before, word, after, GREEN, "Your exit is marked in green in the view.")
    if task == "block-choice":
        detail = "Lift it clear of the table; do not lift the other block."
        return GoalPrompt(before, word, after, RED if goal == "red" else BLUE, detail)
    color = BAR if goal.startswith("bar") else SPEAKER
    detail = "Open the drawer, place the object inside and let go."
    return GoalPrompt(before, word, after, color, detail)


def device_kind(task: str) -> str:
    """``car`` or ``arm``: which control table the pages show."""
    return "car" if task == "intersection" else "arm"


CONTROLS: dict[str, list[tuple[str, str, str]]] = {
    # (what it does, gamepad, keyboard)
    "car": [
        ("steer", "left stick", "A / D or ← / →"),
        ("throttle", "right stick up or RT", "W or ↑"),
        ("brake", "right stick down or LT", "S or ↓"),
    ],
    "arm": [
        ("forward / back, left / right", "left stick", "W / S, A / D"),
        ("up / down", "right stick up / down", "R / F"),
        ("turn the gripper", "right stick left / right", "Q / E"),
        ("roll, tip the gripper", "D-pad", "← / →, ↑ / ↓"),
        ("close gripper", "RT or A", "Space"),
        ("open gripper", "LT or B", "Shift"),
    ],
}
