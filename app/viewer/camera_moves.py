"""Move one viser client's camera every frame, cheaply.

``client.camera.position = p`` then ``client.camera.look_at = l`` (viser's
:class:`~viser.CameraHandle` setters) each solve the camera's orientation again from position,
look-at point and up direction — a chain of small numpy and ``viser.transforms`` calls, which
was most of the cost of one frame's viewer update in the server (``disco bench web
--participants N``: docs/performance.md). A chase camera moves every client every frame, so
:func:`move_camera` sends the same messages the two setters send, with the same no-op when
nothing moved and the same position and look-at point kept for the client, and leaves the
orientation to the client's own next report (``ViewerCameraMessage``: a viewer reports its camera
after every move). Nothing in this app reads a client's camera orientation on the server.

It relies on two internals of viser 1.1 (the version is pinned): the handle's ``_state`` and the
client's ``_websock_connection``; where they are missing it returns False and the caller uses the
setters.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.viewer.geometry import all_close


def move_camera(client: Any, position: Any, look_at: Any) -> bool:
    """What ``client.camera.position = position; client.camera.look_at = look_at`` sends and
    keeps (their ``np.allclose`` tests, argument order included), without solving the
    orientation (see the module docstring); call it inside
    ``client.atomic()``. Raises ``AssertionError`` while the client has not reported its camera
    yet and ``ValueError`` for a non-finite point, as the setters do; False where this viser
    lacks the internals relied on (nothing was sent)."""
    try:
        from viser import _messages

        state = client.camera._state
        queue = client._websock_connection.queue_message
        state.position, state.look_at, state.update_timestamp  # noqa: B018 (all present)
    except (ImportError, AttributeError):
        return False
    pos = np.asarray(position, dtype=np.float64).reshape(3)
    look = np.asarray(look_at, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(look))):
        raise ValueError(f"camera position and look-at must be finite, got {pos}, {look}")
    if state.update_timestamp == 0.0:
        raise AssertionError("the client has not reported its camera yet")
    if not all_close(pos, state.position):
        # the position setter moves the look-at point with the camera, then sends both
        shifted = state.look_at + (pos - state.position)
        state.position = pos
        queue(_messages.SetCameraPositionMessage(_vec(pos)))
        if not all_close(state.look_at, shifted):
            state.look_at = shifted
            queue(_messages.SetCameraLookAtMessage(_vec(shifted)))
        state.update_timestamp = time.time()
    if not all_close(state.look_at, look):
        state.look_at = look
        queue(_messages.SetCameraLookAtMessage(_vec(look)))
        state.update_timestamp = time.time()
    return True


def _vec(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))
