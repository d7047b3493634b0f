"""One viser server per session: :class:`LiveViewer` starts it on 127.0.0.1 and a free port (no
share button, no logo) with the session's :class:`~app.viewer.scene.SceneView` in it; the
FastAPI app reaches it through :mod:`app.proxy`.

Only the proxy may open its websocket. viser has no authentication, and a loopback port is
reachable by every local user and by any web page the machine's browser opens (a browser's
websocket is not bound by the same-origin policy). So each server closes, before sending it
anything, every websocket whose opening handshake lacks :data:`VIEWER_SECRET_HEADER` with this
process's :func:`viewer_secret` — a header browsers cannot set on a websocket, and a value only
this process (whose proxy adds it) knows. viser 1.1 offers no hook into its websocket handshake,
so the check is a connect callback of its websocket server, which runs after the handshake and
before the client's first message (:func:`_require_secret`). Its plain HTTP answers — viser's
client build, the same files as in the wheel — stay open.
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from types import TracebackType
from typing import Any

import viser

from app.viewer.pacing import PosePacer
from app.viewer.scene import SceneView
from sim.scene import Poses, SceneDescription, ViewFrames

log = logging.getLogger(__name__)

VIEWER_SECRET_HEADER = "X-Disco-Viewer-Secret"
_SECRET = secrets.token_urlsafe(32)  # per process: made at import, never written anywhere
REFUSED_CODE = 1008  # policy violation: the close code a websocket without the secret gets


def viewer_secret() -> str:
    """This process's secret for its viewers' websockets (the proxy sends it upstream)."""
    return _SECRET


def _require_secret(server: viser.ViserServer, secret: str) -> None:
    """Make ``server`` close every websocket whose handshake lacks the header with ``secret``
    before anything is sent to it, and close any that connected before this check existed."""
    infra = server._websock_server
    # client id -> websockets ServerConnection; viser 1.1 fills it before the connect callbacks
    # run and starts streaming only after they all returned
    live = infra._live_connections

    async def gate(client: Any) -> None:
        connection = live.get(client.client_id)
        if connection is None:  # cannot check it: refuse by failing the handler
            raise ConnectionRefusedError("viewer connection without a handshake")
        given = connection.request.headers.get(VIEWER_SECRET_HEADER, "")
        if not secrets.compare_digest(given.encode(), secret.encode()):
            await connection.close(REFUSED_CODE, "connect through the study server")

    infra.on_client_connect(gate)
    infra.disconnect_all_clients()  # a connection made in the moment before the gate existed


class LiveViewer:
    """One viser server for one session, on 127.0.0.1 and a free port; use :meth:`start`."""

    def __init__(self, server: viser.ViserServer, view: SceneView) -> None:
        self.server = server
        self.view = view
        self.pid = os.getpid()  # where it runs: this process
        self._stopped = False
        self.pacer = PosePacer()
        self._pace_lock = threading.Condition()
        self._pace_thread: threading.Thread | None = None

    @classmethod
    def start(
        cls,
        scene: SceneDescription,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        dark_mode: bool = False,
        goal: str | None = None,
        shadows: bool = True,
        show_panel: bool = False,
        secret: str | None = None,
        **view_kwargs: Any,
    ) -> LiveViewer:
        """Start a server (no share button, no logo) and build ``scene`` in it.

        ``shadows=False`` turns off the default lights' shadows (much cheaper for software
        WebGL); ``show_panel=False`` minimises viser's control panel (participants need none);
        ``secret`` is the header value its websockets need (default: this process's
        :func:`viewer_secret`; a viewer in its own process is given the server's).
        """
        if not 0 <= port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {port}")
        server = viser.ViserServer(host=host, port=port, verbose=False)
        try:
            _require_secret(
                server, secret or _SECRET
            )  # first: nothing of the study is sent before the gate
            server.gui.configure_theme(
                dark_mode=dark_mode,
                show_logo=False,
                show_share_button=False,
                control_layout="floating",
            )
            server.scene.configure_default_lights(enabled=True, cast_shadow=shadows)
            # viser's default HDRI environment light washes the scene's colours out (the brown
            # table and the blocks rendered nearly white); the default lights alone show them.
            server.scene.configure_environment_map(None)
            if not show_panel:
                server.gui.main_panel.minimize()
            view = SceneView(server, scene, goal=goal, **view_kwargs)
        except BaseException:
            server.stop()
            raise
        return cls(server, view)

    @property
    def port(self) -> int:
        """The bound port (what the proxy's ``resolve`` returns)."""
        return int(self.server.get_port())

    @property
    def running(self) -> bool:
        """False once :meth:`stop` was called."""
        return not self._stopped

    def update(self, poses: Poses, share: float = 1.0) -> int:
        """See :meth:`SceneView.update` (what is left of a paced frame is dropped)."""
        self.pacer.clear()
        return self.view.update(poses, share)

    def update_frames(self, frames: ViewFrames) -> None:
        """Show a control frame's batches at their times (:class:`~app.viewer.pacing.PosePacer`)
        from a thread of this viewer; returns at once."""
        with self._pace_lock:
            self.pacer.push(frames)
            if self._pace_thread is None:
                self._pace_thread = threading.Thread(
                    target=self._pace, name="viewer-pacer", daemon=True
                )
                self._pace_thread.start()
            self._pace_lock.notify()

    def _pace(self) -> None:
        while not self._stopped:
            with self._pace_lock:
                due = self.pacer.next_due()
                wait = None if due is None else due - time.monotonic()
                if wait is None or wait > 0:
                    self._pace_lock.wait(timeout=wait)
                    continue
            batch = self.pacer.take(time.monotonic())
            if batch is not None:
                try:
                    self.view.update(*batch)
                except Exception:  # a viewer that fails one batch shows the next
                    log.exception("viewer: a pose batch failed")

    @property
    def has_markers(self) -> bool:
        """Whether the scene has goal markers (:meth:`SceneView.marker_geoms`)."""
        return bool(self.view.marker_geoms())

    def heading_deg(self) -> float:
        """See :meth:`SceneView.heading_deg`."""
        return self.view.heading_deg()

    @property
    def updates(self) -> int:
        """Pose batches applied so far (:attr:`SceneView.updates`)."""
        return self.view.updates

    @property
    def clients(self) -> int:
        """Browsers connected now."""
        return len(self.server.get_clients())

    def set_goal(self, goal: str | None) -> None:
        """See :meth:`SceneView.set_goal`."""
        self.view.set_goal(goal)

    def stop(self) -> None:
        """Stop the server (idempotent); connected clients are disconnected."""
        if not self._stopped:
            self._stopped = True
            with self._pace_lock:
                self._pace_lock.notify()
            self.server.stop()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
