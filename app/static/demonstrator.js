/*
 * disco-study demonstrator page: record episodes into a demonstration set.
 *
 * The same input (input.js) and 3-D view as the participant's live page. The page polls
 * data-status a few times a second; Start posts data-begin, "Discard the last episode" posts
 * data-discard. Between episodes it shows the outcome (kept or not), then the next goal and the
 * progress per goal, without reloading.
 */
(function () {
  "use strict";
  const d = document.body.dataset;
  const $ = (id) => document.getElementById(id);
  const POLL_MS = 250;
  const show = (el, on) => el && (el.hidden = !on);

  let input = null;
  if (d.input && window.DiscoInput) {
    input = DiscoInput.startPage(d.input);
    window.discoInput = input; // for tests and the console
  }

  const loadView = window.DiscoInput ? DiscoInput.viewLoader(d.view, input) : () => {};

  const msg = $("message");
  function message(text) {
    msg.textContent = text || "";
    show(msg, !!text);
  }

  function post(url) {
    return fetch(url, { method: "POST", headers: { Accept: "application/json" } }).then((r) =>
      r.json().then((j) => ({ ok: r.ok, j: j })),
    );
  }

  const startBtn = $("start");
  const discardBtn = $("discard");
  startBtn.addEventListener("click", () => {
    startBtn.disabled = true;
    startBtn.blur(); // Space is a control key: it must not press Start again
    post(d.begin)
      .then(({ ok, j }) => {
        if (!ok) {
          message(j.detail || "cannot start now");
          startBtn.disabled = false;
        } else {
          message("");
          apply(j);
        }
      })
      .catch(() => {
        message("no connection to the server; trying again…");
        startBtn.disabled = false;
      });
  });
  discardBtn.addEventListener("click", () => {
    discardBtn.disabled = true;
    discardBtn.blur();
    post(d.discard)
      .then(({ ok, j }) => {
        if (!ok) message(j.detail || "cannot discard now");
        else {
          message("The last episode was discarded; record it again.");
          apply(j);
        }
      })
      .finally(() => (discardBtn.disabled = false));
  });

  function setPrompt(p) {
    show($("goal"), !!p);
    if (!p) return;
    $("goal-before").textContent = p.before;
    $("goal-word").textContent = p.word;
    $("goal-word").style.color = p.color;
    $("goal-after").textContent = p.after;
    $("goal-detail").textContent = p.detail || "";
  }

  const OUTCOMES = {
    success: "Success",
    wrong: "Wrong goal",
    crash: "Crash",
    timeout: "Time is up",
  };
  let lastRun = null;
  let lastAt = 0;
  let shownEnd = null;
  let endAt = 0;
  function apply(s) {
    lastAt = performance.now();
    lastRun = s.run;
    if (s.viewer) loadView();
    const run = s.run;
    const busy = run && (run.phase === "countdown" || run.phase === "starting" || run.phase === "running");
    startBtn.hidden = !!busy || s.complete;
    startBtn.disabled = !!busy;
    show($("complete"), s.complete && !busy);
    setPrompt(busy ? run.prompt : s.next_prompt);
    $("goal").querySelector(".hint").textContent = busy ? "Your goal" : "Next goal";
    for (const g of s.set.goals) {
      const row = document.querySelector('#progress tr[data-goal="' + g.goal + '"] .kept');
      if (row) row.textContent = String(g.kept);
    }
    $("kept-total").textContent = String(s.set.kept);
    const last = s.last;
    show(discardBtn, !busy && !!last && last.kept);
    if (busy) {
      shownEnd = null;
      show($("outcome"), false);
    } else if (run && run.phase === "error") {
      message(run.message);
    } else if (run && run.phase === "finished" && last && shownEnd !== run) {
      shownEnd = run;
      endAt = performance.now();
      let title = last.status === "aborted" ? "Episode stopped" : OUTCOMES[last.outcome] || "Episode over";
      let text = last.kept ? "Kept. Press Start for the next one." : "Not kept. Press Start to try again.";
      if (last.status === "aborted" && last.reason === "disconnect") text = "The connection was lost; it was not kept.";
      $("outcome-title").textContent = title;
      $("outcome-text").textContent = text;
      show($("outcome"), true);
    }
    if (shownEnd && performance.now() - endAt > 4000) show($("outcome"), false);
  }

  function frame() {
    const run = lastRun;
    const since = (performance.now() - lastAt) / 1000;
    const cd = $("countdown");
    const hud = $("hud");
    if (run && (run.phase === "countdown" || run.phase === "starting")) {
      const left = Math.max(0, run.countdown_s - since);
      show(cd, true);
      cd.textContent = left > 0 ? String(Math.ceil(left)) : "Go!";
      show(hud, false);
    } else if (run && run.phase === "running") {
      show(cd, false);
      show(hud, true);
      const left = run.time_left_s === null ? run.time_limit_s : Math.max(0, run.time_left_s - since);
      $("time-left").textContent = left.toFixed(1) + " s";
    } else {
      show(cd, false);
      show(hud, false);
    }
    requestAnimationFrame(frame);
  }

  let failures = 0;
  function poll() {
    fetch(d.status, { headers: { Accept: "application/json" }, cache: "no-store" })
      .then((r) => {
        if (r.status === 404) throw new Error("gone");
        return r.json();
      })
      .then((s) => {
        failures = 0;
        apply(s);
      })
      .catch(() => {
        failures += 1;
        if (failures === 8) message("Lost the connection to the server; retrying…");
      })
      .finally(() => setTimeout(poll, POLL_MS));
  }
  requestAnimationFrame(frame);
  poll();
})();
