/*
 * disco-study pre-study check (p_check.html): measures for data-measure-s seconds, then posts
 * what the page saw to data-check; the server adds its own measurement of the input channel's
 * round trip (it pings this page through input.js), applies the study's thresholds and answers
 * which requirements failed, with what to do about each.
 *
 * The page measures: window.isSecureContext; the device input.js reads (DiscoInput, started by
 * participant.js) and whether it moved (a stick or SpaceMouse axis away from its first reading
 * or from centre, a button or a control key pressed); and requestAnimationFrame callbacks per
 * second. While it runs it shows the server's round trips from input.js's acknowledgements.
 */
(function () {
  "use strict";
  const d = document.body.dataset;
  const $ = (id) => document.getElementById(id);
  const input = window.discoInput;
  const runBtn = $("run-check");
  const contBtn = $("continue");
  const box = $("check-messages");
  const measureMs = 1000 * Number(d.measureS);  // the study's [check] measure_s
  const ITEM = { "secure-context": "secure", device: "device", "frame-rate": "frames", network: "network", clock: "network" };

  function item(name, state, text) {
    const li = $("c-" + name);
    if (!li) return;
    li.className = state;
    if (text !== undefined) li.querySelector(".detail").textContent = text;
  }
  function messages(list) {
    box.replaceChildren();
    for (const text of list) {
      const p = document.createElement("p");
      p.textContent = text;
      box.appendChild(p);
    }
    box.hidden = list.length === 0;
  }

  const secure = !!window.isSecureContext;
  item("secure", secure ? "ok" : "fail", secure ? "this page is secure" : "this page is not secure");

  function isMoving(first, st) {
    if (st.buttons.some((b) => (typeof b === "number" ? b : b ? 1 : 0) > 0.5)) return true;
    return st.axes.some(function (a, i) {
      const a0 = first && first.device === st.device && i < first.axes.length ? first.axes[i] : 0;
      return Math.abs(a - a0) > 0.15 || Math.abs(a) > 0.3;
    });
  }

  function run() {
    if (!input) {
      messages(["The page could not start its input. Reload the page; if that does not help, use Chrome or Edge."]);
      return;
    }
    runBtn.disabled = true;
    runBtn.textContent = "Checking…";
    messages([]);
    ["device", "frames", "network"].forEach((n) => item(n, "running", "measuring…"));
    let frames = 0;
    let first = null;
    let moved = false;
    let device = null;
    const t0 = performance.now();
    function frame() {
      frames += 1;
      const st = input.state();
      if (first === null || first.device !== st.device) first = st;
      if (isMoving(first, st)) {
        moved = true;
        device = st.device;
      } else if (!moved) {
        device = st.device;
      }
      item("device", moved ? "ok" : "running", (moved ? "moving: " : "seen: ") + st.device);
      const s = input.stats;
      if (s && s.rtt_p50_ms !== null && s.rtt_p50_ms !== undefined) {
        item("network", "running", "round trip " + Math.round(s.rtt_p50_ms) + " ms (slowest " + Math.round(s.rtt_p95_ms) + " ms)");
      }
      const elapsed = performance.now() - t0;
      if (elapsed < measureMs) {
        requestAnimationFrame(frame);
        return;
      }
      const fps = (frames - 1) / (elapsed / 1000);
      item("frames", "running", Math.round(fps) + " frames per second");
      submit({
        secure_context: secure,
        device: device,
        moved: moved,
        frame_rate_hz: Math.round(fps * 10) / 10,
        measured_s: Math.round(elapsed) / 1000,
        user_agent: String(navigator.userAgent || "").slice(0, Number(d.userAgentMax)),
      });
    }
    requestAnimationFrame(frame);
  }

  function submit(report) {
    fetch(d.check, {
      method: "POST",
      headers: { "Content-Type": "application/json", Accept: "application/json" },
      body: JSON.stringify(report),
    })
      .then((r) => r.json().then((j) => ({ ok: r.ok, j: j })))
      .then(function ({ ok, j }) {
        if (!ok) {
          messages([j.detail ? String(j.detail) : "The check could not be stored. Reload the page."]);
          again("Try again");
          return;
        }
        show(j, report);
      })
      .catch(function () {
        messages(["No connection to the study server. Check your connection, then try again."]);
        again("Try again");
      });
  }

  function again(label) {
    runBtn.textContent = label;
    runBtn.disabled = false;
  }

  function show(j, report) {
    window.discoHold = true; // participant.js: stay on this page until Continue
    const failed = {};
    for (const f of j.failures) failed[ITEM[f.code] || f.code] = f;
    const net = j.network || {};
    item("secure", failed.secure ? "fail" : "ok", failed.secure ? "this page is not secure" : "this page is secure");
    item("device", failed.device ? "fail" : "ok", report.device && report.moved ? "moving: " + report.device : "no device moved");
    item("frames", failed.frames ? "fail" : "ok", Math.round(report.frame_rate_hz) + " frames per second");
    const rtt = net.rtt_p95_ms === null || net.rtt_p95_ms === undefined ? "not measured" : "round trip " + Math.round(net.rtt_p50_ms) + " ms (slowest " + Math.round(net.rtt_p95_ms) + " ms)";
    item("network", failed.network ? "fail" : "ok", rtt);
    const attempts = $("attempts");
    if (j.passed) {
      messages([]);
      attempts.textContent = "All checks passed.";
      runBtn.hidden = true;
      contBtn.hidden = false;
      contBtn.focus();
      return;
    }
    messages(j.failures.map((f) => f.message));
    if (j.screened_out) {
      attempts.textContent = "This setup cannot take part in the study. Thank you for your time.";
      runBtn.hidden = true;
      contBtn.hidden = false;
      return;
    }
    attempts.textContent = "Fix what is marked above, then try again (" + j.attempts_left + (j.attempts_left === 1 ? " attempt" : " attempts") + " left).";
    again("Try again");
  }

  runBtn.addEventListener("click", function () {
    runBtn.blur(); // Space and the arrows are control keys
    run();
  });
  contBtn.addEventListener("click", () => location.reload());
})();
