"""A picture of the arm's depth cue as a participant's view shows it.

    PYTHONPATH=. .venv/bin/python scripts/depth_cue_shot.py docs/images/depth_cue.png \
        [--task block-choice] [--seed 1] [--over blue_block] [--height 0.06] [--beside 0]
        [--no-cue]

Steps the task's environment so the gripper hovers ``--height`` metres above the body named
``--over`` (a block, an object, the cabinet; ``--beside`` metres towards the camera's side of
it), starts the participant's viewer on it as the study
app does (:class:`app.viewer.server.LiveViewer`, shadows off, the depth cue on unless
``--no-cue``), opens it in Debian's headless Chromium (sending the viewer's secret header, as
the study's proxy does) and saves a screenshot of the middle of the view, where the table is,
at 1.5 times the pixels.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from app.bench_web import CHROMIUM_ARGS, browser_problems, chromium_path
from app.viewer.server import VIEWER_SECRET_HEADER, LiveViewer, viewer_secret
from sim.tasks import make_env

VIEWPORT = {"width": 1100, "height": 650}  # the participant page's view, about
CLIP = {"x": 300, "y": 170, "width": 520, "height": 330}  # around the table's middle
RENDER_WAIT_MS = 8000  # software WebGL on a small machine: the scene's meshes take a while
STEP_M = 0.025  # the arm's translation per frame at full deflection


def hover(
    env: object, over: str, height: float, beside: float = 0.0, frames: int = 80
) -> np.ndarray:
    """Step ``env`` (reset) so its end effector ends ``height`` above body ``over``'s origin,
    ``beside`` metres from it along -x."""
    body = env._body_id(over)  # type: ignore[attr-defined]
    for _ in range(frames):
        target = env.data.xpos[body].copy()  # type: ignore[attr-defined]
        target[0] -= beside
        target[2] += height
        delta = target - env.tracked_position()  # type: ignore[attr-defined]
        action = np.zeros(7)
        action[:3] = np.clip(delta / STEP_M, -1.0, 1.0)
        env.step(action)  # type: ignore[attr-defined]
    return env.tracked_position()  # type: ignore[attr-defined]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--task", default="block-choice")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--over", default="blue_block")
    parser.add_argument("--height", type=float, default=0.06)
    parser.add_argument("--beside", type=float, default=0.0)
    parser.add_argument("--no-cue", action="store_true")
    args = parser.parse_args()
    problems = browser_problems()
    if problems:
        print("error: " + "; ".join(problems), file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    env = make_env(args.task)
    env.reset(seed=args.seed)
    ee = hover(env, args.over, args.height, args.beside)
    viewer = LiveViewer.start(env.scene(), shadows=False, depth_cues=not args.no_cue)
    try:
        viewer.update(env.poses())
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
            try:
                page = browser.new_page(viewport=VIEWPORT, device_scale_factor=1.5)
                page.set_extra_http_headers({VIEWER_SECRET_HEADER: viewer_secret()})
                page.goto(f"http://127.0.0.1:{viewer.port}/")
                page.wait_for_timeout(RENDER_WAIT_MS)
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(args.out), clip=CLIP)
            finally:
                browser.close()
    finally:
        viewer.stop()
    print(f"{args.out}: {args.task}, gripper at {np.round(ee, 3).tolist()} over {args.over}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
