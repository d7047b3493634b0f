"""The admin training page with jobs queued, running and done, for docs/training.md.

    .venv/bin/python scripts/screenshot_training.py [--out docs/images] [--seconds 40]

Records a small scripted-expert intersection set into a fresh database, starts ``disco serve``
on it (as ``disco bench web`` does), starts jobs through the page's form — a small one that
finishes, one with the shipped recipe that keeps running, one cancelled — and screenshots
``/admin/training`` in Debian's headless Chromium once the running job has drawn some of its
loss curve.
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

from app.bench_web import CHROMIUM_ARGS, ServeProcess, admin_login, browser_problems, chromium_path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("docs/images"))
    parser.add_argument("--seconds", type=float, default=40.0, help="let the job run this long")
    args = parser.parse_args()
    problems = browser_problems()
    if problems:
        print("; ".join(problems), file=sys.stderr)
        return 2
    import httpx
    from playwright.sync_api import sync_playwright

    from sim.recording import record_demos
    from study.db import open_database
    from study.demo_sets import import_demos

    with tempfile.TemporaryDirectory(prefix="disco-training-shot-") as tmp:
        engine = open_database(f"sqlite:///{Path(tmp) / 'bench.db'}")
        demos = record_demos("intersection", episodes=12, progress=False)
        set_id = import_demos(engine, demos, "intersection expert (12)", source="expert")
        engine.dispose()
        serve = ServeProcess(Path(tmp))
        try:
            with httpx.Client(base_url=serve.base, timeout=30.0) as client:
                serve.wait_ready(client)
                csrf = admin_login(client, serve.password)
                base = {"csrf": csrf, "set_id": str(set_id), "policy": "diffusion", "seed": "0"}
                small = {**base, "steps": "60", "size": "custom", "widths": "16,32"}
                for form in (small, {**base, "size": "small"}, {**base, "size": "medium"}):
                    r = client.post("/admin/training", data=form)
                    if r.status_code != 303:
                        raise SystemExit(f"starting a job failed ({r.status_code}): {r.text[:300]}")
                jobs = client.get("/api/admin/training").json()["jobs"]
                client.post(f"/admin/training/{jobs[0]['id']}/cancel", data={"csrf": csrf})
                time.sleep(args.seconds)
                with sync_playwright() as pw:
                    browser = pw.chromium.launch(
                        executable_path=chromium_path(), args=list(CHROMIUM_ARGS)
                    )
                    page = browser.new_page(viewport={"width": 1250, "height": 900})
                    page.goto(f"{serve.base}/admin/login")
                    page.fill("input[name=password]", serve.password)
                    page.click("button[type=submit]")
                    page.goto(f"{serve.base}/admin/training")
                    page.wait_for_timeout(2500)  # one refresh of the job in flight
                    args.out.mkdir(parents=True, exist_ok=True)
                    page.screenshot(path=str(args.out / "admin_training.png"), full_page=True)
                    browser.close()
                final = client.get("/api/admin/training").json()["jobs"]
                for j in final:
                    print(j["id"], j["status_text"], j["step"], "/", j["total_steps"])
        finally:
            serve.stop()
            log = serve.log_tail(40)
            if re.search(r"Traceback|ERROR", log):
                print(log, file=sys.stderr)
    print(f"wrote {args.out / 'admin_training.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
