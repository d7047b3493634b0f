"""Condition order and goal assignment: the whole trial sequence of a session, fixed up front.

Schemes (``C`` conditions, ``T`` trials per condition, ``G`` goals):

* ``randomized-interleaved`` (default) — ``T`` rounds; each round holds every condition once in
  a fresh seeded random order.
* ``latin-square`` — ``T`` rounds; round ``r`` follows row ``(participant_index + r)`` of a
  balanced Latin square (Williams design: ``C`` rows for even ``C``, ``2C`` for odd), so order
  positions are counterbalanced within and across participants and every condition follows every
  other equally often.
* ``blocked`` — ``C`` blocks of ``T`` trials of one condition; the block order is the Williams row
  of ``participant_index``. Here a "round" is a block.

Goals: each condition's ``T`` goals are whole shuffled passes over the goals plus, when ``G``
does not divide ``T``, a partial pass whose goals are dealt across conditions from one shared
shuffled cycle. So each condition meets each goal equally often when ``G | T`` (counts never
differ by more than one otherwise), and over all conditions the goals are balanced to within one.

``participant_index`` is how many completed, non-pilot sessions the study had when the session
was created (see :mod:`study.session`). Everything random comes from ``seed``: the same arguments
give the same sequence.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from study.config import ORDER_SCHEMES
from study.errors import StudyConfigError


@dataclass(frozen=True)
class PlannedTrial:
    """One entry of a session's planned sequence."""

    index: int  # position in the planned sequence, 0-based
    round: int  # the round (interleaved schemes) or block (blocked); re-runs go at its end
    repetition: int  # this is the condition's repetition-th trial (0-based)
    condition: int  # index into the study's conditions
    goal: str

    def as_dict(self) -> dict:
        return asdict(self)


def williams_square(n: int) -> list[list[int]]:
    """Rows of a balanced Latin square of order ``n`` (``n`` rows if even, ``2n`` if odd and > 1).

    Each row is a permutation of ``range(n)``; each value takes each position equally often, and
    each ordered pair of distinct values is adjacent equally often.
    """
    if n < 1:
        raise StudyConfigError(f"a Latin square needs n >= 1, got {n}")
    # First row 0, 1, n-1, 2, n-2, ...; the other rows add 1, 2, ... modulo n.
    first = [0] + [((k + 1) // 2) if k % 2 else (n - k // 2) % n for k in range(1, n)]
    rows = [[(v + i) % n for v in first] for i in range(n)]
    if n % 2 == 1 and n > 1:
        rows += [list(reversed(row)) for row in rows]
    return rows


def _goal_lists(
    n_conditions: int, goals: tuple[str, ...], trials: int, rng: np.random.Generator
) -> list[list[str]]:
    g = len(goals)
    full, partial = divmod(trials, g)
    lists: list[list[str]] = []
    for _ in range(n_conditions):
        seq: list[str] = []
        for _ in range(full):
            seq.extend(goals[i] for i in rng.permutation(g))
        lists.append(seq)
    if partial:
        cycle = [goals[i] for i in rng.permutation(g)]
        for c in range(n_conditions):
            dealt = [cycle[(c * partial + j) % g] for j in range(partial)]
            lists[c].extend(dealt[i] for i in rng.permutation(partial))
    # Interleave the partial pass randomly with the full passes so it is not always last.
    out = []
    for seq in lists:
        if partial and full:
            blocks = [seq[i * g : (i + 1) * g] for i in range(full)] + [seq[full * g :]]
            order = rng.permutation(len(blocks))
            seq = [goal for b in order for goal in blocks[b]]
        out.append(seq)
    return out


def plan_sequence(
    scheme: str,
    n_conditions: int,
    goals: tuple[str, ...] | list[str],
    trials_per_condition: int,
    seed: int,
    participant_index: int = 0,
) -> list[PlannedTrial]:
    """The full planned sequence of one session (see the module docstring for the schemes)."""
    if scheme not in ORDER_SCHEMES:
        raise StudyConfigError(
            f"order_scheme: unknown scheme {scheme!r}; expected one of {list(ORDER_SCHEMES)}"
        )
    if n_conditions < 1:
        raise StudyConfigError(f"conditions: need at least one, got {n_conditions}")
    if trials_per_condition < 1:
        raise StudyConfigError(f"trials_per_condition: must be >= 1, got {trials_per_condition}")
    goals = tuple(goals)
    if not goals:
        raise StudyConfigError("goals: need at least one goal")
    if participant_index < 0:
        raise StudyConfigError(f"participant_index must be >= 0, got {participant_index}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x0DE2]))
    goal_lists = _goal_lists(n_conditions, goals, trials_per_condition, rng)
    square = williams_square(n_conditions)
    plan: list[PlannedTrial] = []

    def add(round_: int, rep: int, cond: int) -> None:
        plan.append(PlannedTrial(len(plan), round_, rep, cond, goal_lists[cond][rep]))

    if scheme == "blocked":
        block_order = square[participant_index % len(square)]
        for b, cond in enumerate(block_order):
            for rep in range(trials_per_condition):
                add(b, rep, cond)
        return plan
    for r in range(trials_per_condition):
        if scheme == "latin-square":
            order = square[(participant_index + r) % len(square)]
        else:
            order = [int(c) for c in rng.permutation(n_conditions)]
        for cond in order:
            add(r, r, cond)
    return plan
