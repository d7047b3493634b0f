/* disco-study admin pages: copy buttons for links, confirmations, live-session table updates. */
(function () {
  "use strict";

  document.querySelectorAll("button.copy").forEach(function (btn) {
    btn.addEventListener("click", function () {
      const text = btn.dataset.copy;
      const done = () => {
        btn.textContent = "Copied";
        setTimeout(() => (btn.textContent = "Copy"), 1500);
      };
      if (navigator.clipboard && window.isSecureContext) {
        navigator.clipboard.writeText(text).then(done, () => fallback(text, done));
      } else fallback(text, done);
    });
  });
  function fallback(text, done) {
    const ta = document.createElement("textarea");
    ta.value = text;
    document.body.appendChild(ta);
    ta.select();
    try {
      document.execCommand("copy");
      done();
    } finally {
      ta.remove();
    }
  }

  // buttons that destroy something ask first (data-confirm holds the question)
  document.querySelectorAll("button[data-confirm]").forEach(function (btn) {
    btn.addEventListener("click", function (ev) {
      if (!window.confirm(btn.dataset.confirm)) ev.preventDefault();
    });
  });

  // live sessions: refresh the numbers once a second without touching the forms
  const tbody = document.getElementById("live-rows");
  if (!tbody) return;
  function typing() {
    const a = document.activeElement;
    return a && a.tagName === "INPUT" && a.value;
  }
  let limited = false; // live slots are limited (--max-live N > 0)
  function cellText(r) {
    const run = r.run;
    let trial = "", phase = "";
    if (run) {
      trial = (run.is_practice ? "practice" : r.position + 1 + " / " + r.n_trials) + " · " + (run.goal_text || "");
      phase = run.phase;
      if (run.time_left_s !== null) phase += " (" + run.time_left_s + " s left)";
      if (run.outcome) phase += " → " + run.outcome;
      if (run.status === "aborted") phase += " aborted: " + run.reason;
      if (run.detail) phase += " " + run.detail;
    }
    return {
      3: r.state + (r.paused ? " paused" : "") + (r.slot && limited ? " slot" : "") + (r.queue_position ? " queued #" + r.queue_position : ""),
      4: trial,
      5: run ? run.condition : "",
      6: phase,
      7: String(r.input_hz),
      8: r.loop_text,
      9: run ? String(run.late_frames) : "",
      10: r.copilot_text,
      11: r.stutters_text,
      12: r.network_text,
    };
  }
  function refresh() {
    fetch("/api/admin/live", { headers: { Accept: "application/json" }, cache: "no-store" })
      .then((r) => (r.ok ? r.json() : Promise.reject(r.status)))
      .then(function (live) {
        const rows = live.sessions;
        limited = live.admission.max_live > 0;
        const shown = Array.from(tbody.querySelectorAll("tr[data-session]")).map((tr) => tr.dataset.session);
        const now = rows.map((r) => String(r.session_id));
        const queued = Array.from(document.querySelectorAll("tr[data-queued]")).map((tr) => tr.dataset.queued);
        const queueNow = live.admission.queue.map((q) => String(q.session_id));
        const pausedChanged = rows.some(function (r) {
          const tr = tbody.querySelector('tr[data-session="' + r.session_id + '"]');
          return tr && tr.cells[3] && /paused/.test(tr.cells[3].textContent) !== r.paused;
        });
        const moved = shown.join() !== now.join() || queued.join() !== queueNow.join();
        if ((moved || pausedChanged) && !typing()) {
          location.reload();
          return;
        }
        const used = document.getElementById("slots-used");
        if (used) used.textContent = String(live.admission.live);
        live.admission.queue.forEach(function (q) {
          const tr = document.querySelector('tr[data-queued="' + q.session_id + '"]');
          if (tr && tr.cells[5]) tr.cells[5].textContent = Math.round(q.waiting_s) + " s";
        });
        rows.forEach(function (r) {
          const tr = tbody.querySelector('tr[data-session="' + r.session_id + '"]');
          if (!tr) return;
          const cells = cellText(r);
          Object.keys(cells).forEach(function (i) {
            if (tr.cells[i] && tr.cells[i].textContent !== cells[i]) tr.cells[i].textContent = cells[i];
          });
        });
      })
      .catch(function () {})
      .finally(() => setTimeout(refresh, 1000));
  }
  setTimeout(refresh, 1000);
})();
