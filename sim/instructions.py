"""What each goal asks for, in words: one home for the sentences people and datasets read.

The participant page (:mod:`app.goals`) shows the sentence with its key word stressed and
coloured; a LeRobot dataset (:mod:`sim.lerobot`) stores it as each episode's natural-language
task, and reading a foreign dataset maps that text back to a goal.
"""

from __future__ import annotations

import re

from sim.tasks import task_spec

_INTERSECTION = {
    "left": ("Turn ", "LEFT", " at the intersection"),
    "right": ("Turn ", "RIGHT", " at the intersection"),
    "straight": ("Go ", "STRAIGHT", " across the intersection"),
    "u-turn": ("Make a ", "U-TURN", " at the intersection"),
}
_OBJECTS = {"bar": "yellow BAR", "speaker": "black SPEAKER (the cylinder)"}


def goal_phrase(task: str, goal: str) -> tuple[str, str, str] | None:
    """``(before, word, after)``: the goal's sentence split around its key word, or None for a
    pair this module has no words for."""
    if task == "intersection":
        return _INTERSECTION.get(goal)
    if task == "block-choice" and goal in ("red", "blue"):
        return ("Pick up the ", f"{goal.upper()} block", "")
    if task == "drawers" and "->" in goal:
        obj, _, drawer = goal.partition("->")
        if obj in _OBJECTS and drawer in ("left", "right"):
            return ("Put the ", _OBJECTS[obj], f" into the {drawer.upper()} drawer")
    return None


def instruction(task: str, goal: str) -> str:
    """The goal as a plain sentence in lower case ("Turn left at the intersection").

    Raises :class:`sim.tasks.UnknownGoalError` for a goal the task does not have.
    """
    task_spec(task).check_goal(goal)
    phrase = goal_phrase(task, goal)
    sentence = "".join(phrase) if phrase is not None else goal
    return sentence[:1].upper() + sentence[1:].lower()


def _normal(text: str) -> str:
    return re.sub(r"\s+", " ", text).strip().rstrip(".").casefold()


def goal_from_text(task: str, text: str) -> str | None:
    """The goal of ``task`` whose instruction (or name) ``text`` is, ignoring case, extra
    spaces and a final full stop; None if it is none of them."""
    wanted = _normal(text)
    for goal in task_spec(task).goals:
        if wanted in (_normal(instruction(task, goal)), _normal(goal)):
            return goal
    return None
