"""One place for turning an untrusted action into a safe one.

Policy (applies to every task, participant input and policy output alike): the array must have
the task's shape — a wrong shape is a ``ValueError``; NaN becomes 0 (no input on that axis);
+inf / -inf become +1 / -1; everything is then clipped to [-1, 1]. A NaN therefore never reaches
MuJoCo or the bicycle model.
"""

from __future__ import annotations

import numpy as np


class ActionShapeError(ValueError):
    """An action array whose shape does not match the task's action space."""


def sanitize_action(action: object, dim: int, *, batch: bool = False) -> np.ndarray:
    """Return ``action`` as float64 of shape ``(dim,)`` (``(N, dim)`` if ``batch``) in [-1, 1]."""
    try:
        a = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ActionShapeError(f"action is not numeric: {exc}") from None
    expected = f"(N, {dim})" if batch else f"({dim},)"
    if (batch and (a.ndim != 2 or a.shape[1] != dim)) or (not batch and a.shape != (dim,)):
        raise ActionShapeError(f"action has shape {a.shape}, expected {expected}")
    if not np.isfinite(a).all():
        a = np.nan_to_num(a, nan=0.0, posinf=1.0, neginf=-1.0)
    # clip without np.clip's wrapper (a fresh array either way; no NaN is left here)
    return np.minimum(np.maximum(a, -1.0), 1.0)
