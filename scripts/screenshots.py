"""The README's two pictures: a participant in a Block Choice trial and the admin live page.

    .venv/bin/python scripts/screenshots.py [--out docs/images]

Starts ``disco serve`` on free loopback ports with a fresh database (as ``disco bench web``
does), creates a one-trial Block Choice study with DiSCo through the admin form, opens the
participant link in Debian's headless Chromium with a fake gamepad pushing the arm, and
screenshots the participant page mid-trial and the admin "Live sessions" page beside it.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

from app.bench_web import (
    CHROMIUM_ARGS,
    ServeProcess,
    admin_login,
    browser_problems,
    chromium_path,
    live_row,
)

STUDY = """task = "block-choice"
name = "Block Choice pilot"
trials_per_condition = 1
time_limit_s = 60
demographics = []
[practice]
duration_s = 0
[[conditions]]
label = "DiSCo"
copilot = "disco"
"""

# A gamepad whose left stick pushes the arm gently forward and to the left.
GAMEPAD = """
(() => {
  const pad = {id: "Screenshot pad (STANDARD GAMEPAD)", index: 0, connected: true,
    mapping: "standard", timestamp: 0, axes: [-0.35, -0.5, 0, 0],
    buttons: Array.from({length: 17}, () => ({pressed: false, touched: false, value: 0}))};
  navigator.getGamepads = () => { pad.timestamp = performance.now(); return [pad]; };
  window.addEventListener("load", () =>
    window.dispatchEvent(Object.assign(new Event("gamepadconnected"), {gamepad: pad})));
})();
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    args = parser.parse_args()
    problems = browser_problems()
    if problems:
        print("error: " + "; ".join(problems), file=sys.stderr)
        return 2
    import httpx
    from playwright.sync_api import sync_playwright

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="disco-screens-") as tmp:
        serve = ServeProcess(Path(tmp))
        try:
            with httpx.Client(base_url=serve.base, timeout=30.0) as client:
                serve.wait_ready(client)
                csrf = admin_login(client, serve.password)
                r = client.post("/admin/studies", data={"csrf": csrf, "toml": STUDY})
                study_id = int(r.headers["location"].rstrip("/").rsplit("/", 1)[1])
                r = client.post(
                    f"/admin/studies/{study_id}/participants", data={"csrf": csrf, "n": "1"}
                )
                link = r.text.split('data-copy="', 1)[1].split('"', 1)[0]
                with sync_playwright() as pw:
                    browser = pw.chromium.launch(
                        executable_path=chromium_path(), args=list(CHROMIUM_ARGS)
                    )
                    page = browser.new_page(viewport={"width": 1280, "height": 800})
                    page.add_init_script(GAMEPAD)
                    page.goto(link)
                    page.click("#agree")
                    page.wait_for_selector("form[action$='/instructions']", timeout=60_000)
                    page.click("#continue")
                    page.wait_for_selector("#start:not([hidden])", timeout=60_000)
                    page.click("#start")
                    page.wait_for_selector("#hud:not([hidden])", timeout=60_000)
                    deadline = time.monotonic() + 60
                    while time.monotonic() < deadline:
                        run = (live_row(client, study_id) or {}).get("run") or {}
                        if run.get("frames", 0) >= 15:
                            break
                        time.sleep(0.2)
                    time.sleep(0.5)  # let the view catch up with the newest poses
                    page.screenshot(path=str(args.out / "participant.png"))
                    admin = browser.new_context(viewport={"width": 1280, "height": 560})
                    admin_page = admin.new_page()
                    admin_page.goto(serve.base + "/admin/login")
                    admin_page.fill("input[name=password]", serve.password)
                    admin_page.click("button[type=submit]")
                    admin_page.goto(serve.base + "/admin/live")
                    admin_page.wait_for_selector("#live-rows tr td", timeout=30_000)
                    time.sleep(1.5)  # one refresh of the live rows
                    admin_page.screenshot(path=str(args.out / "admin.png"))
                    browser.close()
        finally:
            serve.stop()
    print(f"wrote {args.out / 'participant.png'} and {args.out / 'admin.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
