"""The live sessions' table (admin page and API): each live session's snapshot, its goal in
words, and the cells the page shows (copilot latency, stutters, where and how the loop runs,
the input's network quality)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

from app.admin.queries import finished_stutters
from app.goals import goal_prompt

if TYPE_CHECKING:
    from app.live import LiveManager


def live_rows(manager: LiveManager, ticks_last: int | None = None) -> list[dict[str, Any]]:
    """One row per live session: the manager's snapshot plus the table's text cells
    (``ticks_last``: the tick statistics of each trial's newest periods only)."""
    rows = []
    for live in manager.sessions():
        row = manager.snapshot(live, ticks_last=ticks_last)
        run = row.get("run")
        if run and run.get("goal"):
            run["goal_text"] = goal_prompt(live.task, run["goal"]).plain
        rows.append(row)
    last = finished_stutters(manager.engine, [r["session_id"] for r in rows])
    for r in rows:
        r["stutters_total"] = int(last.get(r["session_id"]) or 0)
        r["copilot_text"], r["stutters_text"] = _copilot_texts(r)
        r["loop_text"] = _loop_text(r)
        r["network_text"] = network_text((r.get("run") or {}).get("network"))
    return rows


def admission_table(manager: LiveManager) -> dict[str, Any]:
    """The slots and the queue (:meth:`LiveManager.admission_view`), each waiter with the
    clock time it joined (``since_text``, this server's local time)."""
    out = manager.admission_view()
    for q in out["queue"]:
        q["since_text"] = time.strftime("%H:%M:%S", time.localtime(q["since"]))
    return out


def _copilot_texts(row: dict[str, Any]) -> tuple[str, str]:
    """The live table's copilot cell (latest plan latency, p50 / p99) and stutters cell (this
    trial's stutters and warm-up frames, then the finished trials' total)."""
    run = row.get("run") or {}
    stats = run.get("copilot_stats") or {}
    latest = stats.get("latency_ms")
    if latest is None:
        latency = "–"
    else:
        latency = (
            f"{latest:.1f} ms (p50 {stats['latency_p50_ms']:.1f} · "
            f"p99 {stats['latency_p99_ms']:.1f})"
        )
    total = f"{row.get('stutters_total', 0)} in finished trials"
    if not stats:
        return latency, total
    trial = f"{stats['stutters']} (warm-up {stats['warmup_frames']})"
    return latency, f"{trial} · {total}"


def _loop_text(row: dict[str, Any]) -> str:
    """The live table's loop cell: periods per second, and where the loop runs at what
    scheduling (``10.0 · process, real-time``) — a loop without real-time priority shows it."""
    run = row.get("run")
    if not run:
        return ""
    hz = run.get("loop_hz")
    loop = run.get("loop") or {}
    priority = str(loop.get("priority", ""))
    if priority.startswith("SCHED_FIFO"):
        sched = "real-time"
    else:
        sched = "normal priority" + (", short slice" if "slice" in priority else "")
    return f"{'–' if hz is None else hz} · {loop.get('where', 'thread')}, {sched}"


def network_text(net: dict[str, Any] | None) -> str:
    """The live table's network cell for a trial in flight or the last one: the input's round
    trip p50 / p95, accepted messages per second and late frames (``–`` before any data)."""
    if not net:
        return "–"
    p50, p95 = net.get("rtt_p50_ms"), net.get("rtt_p95_ms")
    rtt = "RTT –" if p50 is None else f"RTT {p50:.0f} / {p95:.0f} ms"
    rate = net.get("msgs_per_s")
    msgs = "– msg/s" if rate is None else f"{rate:.0f} msg/s"
    return f"{rtt} · {msgs} · {net.get('late_frames', 0)} late"
