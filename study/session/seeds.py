"""Where a session's randomness comes from: every seed derives from the study seed and the
participant's code, so a session replays exactly (and a re-run gets a fresh but fixed seed)."""

from __future__ import annotations

import hashlib

import numpy as np


def derive_order_seed(study_seed: int, participant_code: str) -> int:
    """A session's order seed from the study seed and the participant's code (reproducible)."""
    digest = hashlib.sha256(f"{int(study_seed)}:{participant_code}".encode()).digest()
    return int.from_bytes(digest[:8], "big") >> 2


def main_trial_seed(order_seed: int, planned_index: int, attempt: int) -> int:
    """The seed of attempt ``attempt`` of planned trial ``planned_index``."""
    ss = np.random.SeedSequence([int(order_seed), 0, planned_index, attempt])
    return int(ss.generate_state(1)[0])


def practice_trial_seed(order_seed: int, k: int) -> int:
    """The seed of the ``k``-th practice trial."""
    return int(np.random.SeedSequence([int(order_seed), 1, k]).generate_state(1)[0])
