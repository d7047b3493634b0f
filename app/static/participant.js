/*
 * disco-study participant pages: input (input.js), the 3-D view, the countdown and the HUD.
 *
 * The page says what it is in <body data-*>: data-step (instructions | practice | trial |
 * wait), data-input (the input websocket path), data-view (the viewer URL, on the view
 * origin), data-status / data-begin (the JSON API), data-state and data-trial (what the page
 * was rendered for). It polls the status a few times a second and reloads itself when the
 * session moved on (the server decides the step; a reload always lands on the right page).
 * When every live slot is taken, Start puts the session in the queue: the status then has
 * `queue.position`, the page shows it, and its polls keep the place; the server starts the
 * trial when a slot frees and the page follows (countdown, HUD) without a click.
 */
(function () {
  "use strict";
  const body = document.body;
  const d = body.dataset;
  const $ = (id) => document.getElementById(id);
  const POLL_MS = 250;

  function show(el, on) {
    if (el) el.hidden = !on;
  }
  function fmtClock(s) {
    s = Math.max(0, Math.ceil(s));
    return Math.floor(s / 60) + ":" + String(s % 60).padStart(2, "0");
  }

  // --- input: every page with a device check or live control sends input
  let input = null;
  if (d.input && window.DiscoInput) {
    input = DiscoInput.startPage(d.input);
    window.discoInput = input; // for tests and the console
  }

  // --- the live page
  const loadView = window.DiscoInput ? DiscoInput.viewLoader(d.view, input) : () => {};

  const startBtn = $("start");
  const msg = $("message");
  function message(text) {
    if (!msg) return;
    msg.textContent = text || "";
    show(msg, !!text);
  }
  if (startBtn) {
    startBtn.addEventListener("click", () => {
      startBtn.disabled = true;
      startBtn.blur(); // Space must not press it again: it is a control key
      fetch(d.begin, { method: "POST", headers: { Accept: "application/json" } })
        .then((r) => r.json().then((j) => ({ ok: r.ok, j: j })))
        .then(({ ok, j }) => {
          if (!ok) {
            message(j.detail || "cannot start now");
            startBtn.disabled = false;
          } else {
            apply(j);
          }
        })
        .catch(() => {
          message("no connection to the server; trying again…");
          startBtn.disabled = false;
        });
    });
  }

  let lastRun = null;
  let wasWaiting = false;
  let lostPlace = false;
  let lastAt = 0;
  let finishedAt = null;
  let reloading = false;
  function reload() {
    if (reloading) return;
    reloading = true;
    location.reload();
  }

  function moved(s) {
    if (window.discoHold) return false; // the check page shows its result until Continue
    if (s.state !== d.state) return true;
    if (d.step === "wait") return !s.paused;
    if (d.step === "trial" && String(s.trial_id || "") !== (d.trial || "")) return true;
    return false;
  }

  function apply(s) {
    lastAt = performance.now();
    lastRun = s.run;
    if (s.viewer) loadView();
    const run = s.run;
    const busy = run && (run.phase === "countdown" || run.phase === "starting" || run.phase === "running");
    const waiting = !!s.queue && !busy && !s.paused;
    if (waiting || busy) lostPlace = false;
    else if (wasWaiting && !s.queue && !s.paused) lostPlace = true; // dropped: it was away too long
    wasWaiting = waiting;
    show($("queue"), waiting);
    show($("queue-note"), waiting);
    if (waiting) {
      document.querySelectorAll(".queue-position").forEach((el) => (el.textContent = String(s.queue.position)));
    }
    if (startBtn) {
      startBtn.hidden = !!busy || s.paused || waiting;
      startBtn.disabled = !!busy || waiting;
    }
    if (s.paused && !busy) message("The experimenter has paused the session. Please wait.");
    else if (lostPlace) message("This page was away too long and lost its place in the queue. Press Start to queue again.");
    else if (run && run.phase === "error") message(run.message);
    else if (!busy) message("");
    if (busy) {
      finishedAt = null;
      show($("outcome"), false);
    }
    const pl = $("practice-left");
    if (pl) {
      const used = run && run.phase === "running" && run.elapsed_s ? run.elapsed_s : 0;
      pl.textContent = fmtClock(s.practice_left_s - used);
    }
    // a finished trial: show its outcome briefly, then follow the server to the next step
    if (run && run.phase === "finished" && (d.step === "practice" || run.trial_id === Number(d.trial))) {
      if (finishedAt === null) {
        finishedAt = performance.now();
        showOutcome(run);
      }
      if (performance.now() - finishedAt < 1500) return;
    }
    if (moved(s)) reload();
  }

  const OUTCOMES = {
    success: ["Success!", "You reached the goal."],
    wrong: ["Wrong goal", "That was not the goal you were given."],
    crash: ["Crash", "The car left the road."],
    timeout: ["Time is up", ""],
  };
  function showOutcome(run) {
    const el = $("outcome");
    if (!el) return;
    let t = OUTCOMES[run.outcome] || ["Trial over", ""];
    if (run.status === "aborted") t = ["Trial stopped", run.reason === "disconnect" ? "The connection was lost." : ""];
    $("outcome-title").textContent = t[0];
    $("outcome-text").textContent = t[1];
    show(el, true);
    show($("hud"), false);
    show($("countdown"), false);
  }

  // the countdown and the HUD run from the last status, between polls
  function frame() {
    const run = lastRun;
    const since = (performance.now() - lastAt) / 1000;
    const cd = $("countdown");
    const hud = $("hud");
    if (run && (run.phase === "countdown" || run.phase === "starting")) {
      const left = Math.max(0, run.countdown_s - since);
      show(cd, true);
      if (cd) cd.textContent = left > 0 ? String(Math.ceil(left)) : "Go!";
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
    if (!d.status || reloading) return;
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

  if (d.step === "practice" || d.step === "trial") requestAnimationFrame(frame);
  if (d.status) poll();
})();
