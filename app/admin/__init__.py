"""The experimenter's pages (``/admin/...``) and JSON API (``/api/admin/...``).

Every route here except the login form needs a valid admin session: pages redirect (303) to
``/admin/login``, everything else gets 401. Every state-changing request also needs the
session's CSRF token (form field ``csrf`` or header ``X-CSRF-Token``): 403 without it.

Pages: the study list; a new study from a form (task and the main options) or pasted TOML;
editing a study with the same form (every field until a participant opens a link, then only
the name: :func:`study.store.update_study`); a study (conditions and whether their copilots can
run, participants and their session state, new participant links — shown once, since only their
hashes are stored —, the trials that ran with a Replay link each, the long-table CSV, the
analysis, pilot bots); a trial replay (:mod:`app.replay`, a viser view with Play / Pause and a
frame slider); live sessions (step, trial, condition, input rate, loop rate, late control
periods, copilot plan latency — newest, p50 / p99 — and stutters; pause / resume, abort the
trial with a reason, end the session); the checkpoint registry (each task's registered
checkpoints with their evaluation; register a file, queue an evaluation, delete:
:mod:`study.registry`); training (start a job on a demo set, the jobs with their
loss curves, cancel one: :mod:`app.admin.routes_training`); demonstration sets
(:mod:`app.admin.routes_demos`).
The live rows of the API also carry the counters ``disco bench web`` reads (accepted input
messages, viewer pose updates, the control loop's tick jitter).

* :mod:`app.admin.routers` — the three routers the app includes (login, pages, API);
* :mod:`app.admin.routes_auth`, :mod:`app.admin.routes_studies`, :mod:`app.admin.routes_live`,
  :mod:`app.admin.routes_checkpoints`, :mod:`app.admin.routes_api` — the routes, per resource;
* :mod:`app.admin.deps` — the session guard and the CSRF check the routes depend on;
* :mod:`app.admin.queries` — the database reads behind the pages (no request in sight);
* :mod:`app.admin.live_table` — the live sessions' rows and their table cells;
* :mod:`app.admin.actions` — pause / resume / abort / end, shared by the pages and the API;
* :mod:`app.admin.bot_jobs` — pilot bot runs in child processes;
* :mod:`app.admin.training_view` — the training jobs' rows, loss curves and form defaults.
"""
