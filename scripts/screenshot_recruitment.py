"""The open link's and the withdrawal's pages, for docs/experimenter.md.

    .venv/bin/python scripts/screenshot_recruitment.py [--out docs/images]

Starts the app in-process on a fresh SQLite database with a Prolific-style study (an open
link, a cap of one, a completion code), walks one participant through the link to the end
page (the trial run by the study core with a scripted input, the pages in Debian's headless
Chromium), and screenshots: the end page with the completion code, a second visitor's "this
study is full", the withdraw confirmation, the "You have withdrawn" page and the admin study
page with the open link.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from app.bench_demos import InProcessServer
from app.bench_web import CHROMIUM_ARGS, browser_problems, chromium_path

PASSWORD = "screenshot-password"
CONFIG = {
    "task": "intersection",
    "name": "Intersection online",
    "conditions": [{"label": "No Copilot"}],
    "trials_per_condition": 1,
    "practice": {"duration_s": 0},
    "demographics": [],
    "questionnaires": {"nasa_tlx": "never"},
    "recruitment": {
        "open_link": True,
        "participant_id_param": "PROLIFIC_PID",
        "store_params": ["STUDY_ID", "SESSION_ID"],
        "max_participants": 1,
        "completion_url": "https://app.prolific.com/submissions/complete",
        "completion_code": "C1A2B3C4",
        "screenout_url": "https://app.prolific.com/submissions/complete?cc=CSCREEN",
    },
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    args = parser.parse_args()
    problems = browser_problems()
    if problems:
        print("; ".join(problems), file=sys.stderr)
        return 2
    from playwright.sync_api import sync_playwright

    from study.config import StudyConfig
    from study.db import transaction
    from study.models import Study
    from study.runner import ScriptedInput
    from study.session.trials import run_next_trial
    from study.store import create_study
    from study.testing import LineWorld

    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="disco-recruit-shot-") as tmp:
        app = InProcessServer(
            database_url=f"sqlite:///{Path(tmp) / 'shots.db'}",
            admin_password=PASSWORD,
            admin_file=Path(tmp) / "admin.json",
            max_live=0,
        )
        try:
            server = app.server
            study_id = create_study(server.engine, StudyConfig.parse(CONFIG))
            with transaction(server.engine) as db:
                slug = db.get(Study, study_id).open_slug
            link = f"{app.base}/s/{slug}?PROLIFIC_PID=5f0c1e2d3a4b&STUDY_ID=st1&SESSION_ID=se1"
            with sync_playwright() as pw:
                browser = pw.chromium.launch(
                    executable_path=chromium_path(), args=list(CHROMIUM_ARGS)
                )
                page = browser.new_page(viewport={"width": 900, "height": 640})
                page.goto(link)
                page.click("#agree")
                page.click("button[type=submit]")  # the instructions
                token = page.url.rsplit("/p/", 1)[1]
                live = server.manager.lookup(token)
                assert live is not None
                run_next_trial(
                    server.flow,
                    live.session_id,
                    ScriptedInput([[1.0, 0.0]]),
                    env_factory=lambda task: LineWorld(),
                )
                page.goto(f"{app.base}/p/{token}")
                for item in ("ease", "control", "effect"):
                    page.check(f"input[name={item}][value='4']")
                page.click("button[type=submit]")
                page.wait_for_selector("#completion-code")
                page.screenshot(path=str(args.out / "participant_done_code.png"))
                # stay on the end page (no redirect away) for the withdrawal shots
                other = browser.new_page(viewport={"width": 900, "height": 420})
                other.goto(f"{app.base}/s/{slug}?PROLIFIC_PID=another")
                other.screenshot(path=str(args.out / "participant_full.png"))
                confirm = browser.new_page(viewport={"width": 900, "height": 520})
                confirm.goto(f"{app.base}/p/{token}/withdraw")
                confirm.screenshot(path=str(args.out / "participant_withdraw.png"))
                confirm.click("#confirm-withdraw")
                confirm.wait_for_selector("#withdrawn")
                confirm.screenshot(path=str(args.out / "participant_withdrawn.png"))
                admin = browser.new_page(viewport={"width": 1250, "height": 700})
                admin.goto(f"{app.base}/admin/login")
                admin.fill("input[name=password]", PASSWORD)
                admin.click("button[type=submit]")
                admin.goto(f"{app.base}/admin/studies/{study_id}")
                admin.screenshot(path=str(args.out / "admin_open_link.png"))
                browser.close()
        finally:
            app.stop()
    for name in ("done_code", "full", "withdraw", "withdrawn"):
        print(f"wrote {args.out / f'participant_{name}.png'}")
    print(f"wrote {args.out / 'admin_open_link.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
