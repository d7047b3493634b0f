/*
 * disco-study participant input: gamepad (Gamepad API), SpaceMouse (WebHID) and keyboard,
 * sent as stamped, sequenced JSON over our own websocket (see app/input/channel.py for the format).
 *
 *   const input = DiscoInput.start({ url: "ws://host/input/TOKEN", hz: 100,
 *                                    display: element, onStats: (s) => ... });
 *   input.captureFrame(iframe);          // keep keys (and focus) away from the viser iframe
 *   await input.connectSpaceMouse();     // needs a user gesture (a button click)
 *   input.stop();
 *
 * Options: url (required), hz (send rate, 1-250, default 100), display (element for the live
 * device check), onStats(stats) (the server's acknowledgements, ~4/s, with its round-trip
 * times: the server pings, the page answers each ping at once), onSample(msg, state)
 * (each sent message), onPoll(state) (each animation frame), onStatus(text), reconnectMs.
 *
 * Sending runs on a timer at `hz` (default 100 Hz, so >= 60 Hz even when the display runs at
 * 60 Hz); the gamepad is polled in requestAnimationFrame for the live display and again at each
 * send, so every message carries the freshest state. Device in use: SpaceMouse if connected,
 * else the first gamepad, else the keyboard (always available).
 */
(function () {
  "use strict";

  // Must match app/input/channel.py KEYBOARD_KEYS (checked by tests/test_web_input.py).
  const KEYBOARD_KEYS = [
    "KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "KeyR", "KeyF",
    "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight", "Space", "ShiftLeft", "ShiftRight",
  ];
  const KEY_SET = new Set(KEYBOARD_KEYS);
  const MAX_AXES = 16;
  const MAX_BUTTONS = 32;
  // 3Dconnexion: Logitech-era (0x046d) and 3Dconnexion (0x256f) vendor ids; generic desktop /
  // multi-axis controller usage, so Logitech mice and keyboards are not offered.
  const SPACEMOUSE_FILTERS = [
    { vendorId: 0x046d, usagePage: 0x01, usage: 0x08 },
    { vendorId: 0x256f, usagePage: 0x01, usage: 0x08 },
  ];
  function isSpaceMouse(dev) {
    const vendor = SPACEMOUSE_FILTERS.some((f) => f.vendorId === dev.vendorId);
    const multiAxis = (dev.collections || []).some((c) => c.usagePage === 0x01 && c.usage === 0x08);
    return vendor && multiAxis;
  }
  const SPACEMOUSE_FULL_SCALE = 350; // typical |raw| at full deflection

  function clamp(x, lo, hi) {
    if (typeof x !== "number" || !isFinite(x)) return 0;
    return x < lo ? lo : x > hi ? hi : x;
  }
  function round4(x) {
    return Math.round(x * 1e4) / 1e4;
  }
  function isFormField(el) {
    if (!el || !el.tagName) return false;
    const tag = el.tagName.toUpperCase();
    return tag === "INPUT" || tag === "TEXTAREA" || tag === "SELECT" || el.isContentEditable;
  }

  function start(options) {
    const opts = Object.assign({ hz: 100, reconnectMs: 1000 }, options || {});
    if (!opts.url) throw new Error("DiscoInput.start needs options.url (the input websocket)");
    const hz = clamp(Number(opts.hz), 1, 250) || 100;

    const held = new Set();
    const spacemouse = { device: null, axes: [0, 0, 0, 0, 0, 0], buttons: [false, false] };
    let ws = null;
    let seq = 0;
    let sent = 0;
    let stopped = false;
    let timer = null;
    let raf = null;
    let reconnectTimer = null;
    let lastMsg = null;
    let lastStats = null;
    let shown = "";
    const captured = [];

    function status(text) {
      if (opts.onStatus) opts.onStatus(text);
    }

    // --- websocket
    function connect() {
      if (stopped) return;
      let socket;
      try {
        socket = new WebSocket(opts.url);
      } catch (e) {
        status("input: bad websocket url " + opts.url);
        return;
      }
      ws = socket;
      seq = 0; // the server tracks seq per connection
      socket.onopen = function () {
        status("input: connected");
      };
      socket.onmessage = function (ev) {
        try {
          const m = JSON.parse(ev.data);
          if (m && m.type === "ping" && Number.isInteger(m.n)) {
            // the server times the round trip (app/input/network.py): answer at once
            socket.send(JSON.stringify({ pong: m.n, t: round4(performance.timeOrigin + performance.now()) }));
          } else if (m && m.type === "stats") {
            lastStats = m;
            if (opts.onStats) opts.onStats(m);
          }
        } catch (e) {
          /* not ours: ignore */
        }
      };
      socket.onclose = function (ev) {
        if (ws === socket) ws = null;
        status("input: disconnected (" + ev.code + (ev.reason ? " " + ev.reason : "") + ")");
        if (!stopped) reconnectTimer = setTimeout(connect, opts.reconnectMs);
      };
      socket.onerror = function () {
        /* onclose follows */
      };
    }

    // --- devices
    function firstGamepad() {
      if (!navigator.getGamepads) return null;
      let pads;
      try {
        pads = navigator.getGamepads();
      } catch (e) {
        return null; // insecure context or blocked by permissions policy
      }
      for (const gp of pads || []) if (gp && gp.connected !== false) return gp;
      return null;
    }

    function readState() {
      if (spacemouse.device) {
        return {
          device: "spacemouse",
          axes: spacemouse.axes.map((a) => round4(clamp(a, -1, 1))),
          buttons: spacemouse.buttons.slice(0, MAX_BUTTONS),
        };
      }
      const gp = firstGamepad();
      if (gp) {
        const axes = Array.from(gp.axes || []).slice(0, MAX_AXES).map((a) => round4(clamp(a, -1, 1)));
        const buttons = Array.from(gp.buttons || []).slice(0, MAX_BUTTONS).map(function (b) {
          if (typeof b === "number") return round4(clamp(b, 0, 1));
          if (b && typeof b.value === "number" && b.value > 0 && b.value < 1) {
            return round4(clamp(b.value, 0, 1));
          }
          return !!(b && (b.pressed || b.value >= 1));
        });
        return { device: "gamepad", axes: axes, buttons: buttons, id: gp.id };
      }
      return { device: "keyboard", axes: [], buttons: KEYBOARD_KEYS.map((k) => held.has(k)) };
    }

    function tick() {
      const st = readState();
      const msg = {
        seq: seq,
        t: round4(performance.timeOrigin + performance.now()),
        axes: st.axes,
        buttons: st.buttons,
        device: st.device,
      };
      lastMsg = msg;
      // skip (and do not count) a frame while the socket is backed up: input is a state, not a log
      if (ws && ws.readyState === WebSocket.OPEN && ws.bufferedAmount < 16384) {
        ws.send(JSON.stringify(msg));
        seq += 1;
        sent += 1;
      }
      if (opts.onSample) opts.onSample(msg, st);
    }

    let frames = 0;
    function frame() {
      if (stopped) return;
      frames += 1;
      // poll every frame; redraw the device display at ~15 Hz (cheap on a busy main thread)
      const st = readState();
      if (opts.onPoll) opts.onPoll(st);
      if (opts.display && frames % 4 === 0) {
        const html = render(st, lastStats, sent);
        if (html !== shown) opts.display.innerHTML = shown = html;
      }
      raf = requestAnimationFrame(frame);
    }

    // --- keyboard: capture phase, before anything in the page (or the viser iframe) sees it
    function onKeyDown(ev) {
      if (!KEY_SET.has(ev.code) || isFormField(ev.target)) return;
      held.add(ev.code);
      ev.preventDefault();
      ev.stopImmediatePropagation();
    }
    function onKeyUp(ev) {
      if (!KEY_SET.has(ev.code)) return;
      held.delete(ev.code);
      if (!isFormField(ev.target)) {
        ev.preventDefault();
        ev.stopImmediatePropagation();
      }
    }
    function onBlur() {
      held.clear(); // a blur swallows the key-ups
    }
    function listen(win) {
      win.addEventListener("keydown", onKeyDown, true);
      win.addEventListener("keyup", onKeyUp, true);
      win.addEventListener("blur", onBlur);
    }
    function unlisten(win) {
      try {
        win.removeEventListener("keydown", onKeyDown, true);
        win.removeEventListener("keyup", onKeyUp, true);
        win.removeEventListener("blur", onBlur);
      } catch (e) {
        /* cross-origin or gone */
      }
    }

    /* Keep keys away from the viser iframe (its client binds WASD/QE/arrows to the camera on
     * its own document). Non-interactive (the default): the iframe gets no pointer events and
     * no focus, so every key reaches this page. Interactive (the participant may orbit): a
     * same-origin iframe is also listened to in its capture phase (viser never sees our keys);
     * a cross-origin one cannot be, so focus is taken back whenever it takes it. */
    function captureFrame(iframe, frameOpts) {
      const interactive = !!(frameOpts && frameOpts.interactive);
      iframe.setAttribute("tabindex", "-1");
      if (!interactive) iframe.style.pointerEvents = "none";
      function hook() {
        // on every load: each new document gets a new inner window (listeners do not carry
        // over from about:blank); adding the same listener twice is a no-op
        try {
          const win = iframe.contentWindow;
          if (win) {
            listen(win);
            if (captured.indexOf(win) < 0) captured.push(win);
          }
        } catch (e) {
          /* cross-origin: handled by taking focus back below */
        }
      }
      iframe.addEventListener("load", hook);
      hook();
      window.addEventListener("blur", function () {
        setTimeout(function () {
          if (!stopped && document.activeElement === iframe) {
            iframe.blur();
            window.focus();
          }
        }, 0);
      });
    }

    // --- SpaceMouse over WebHID
    function onReport(ev) {
      parseSpaceMouseReport(ev.reportId, ev.data, spacemouse);
    }
    async function useDevice(dev) {
      if (!dev.opened) await dev.open();
      dev.addEventListener("inputreport", onReport);
      spacemouse.device = dev;
      spacemouse.axes = [0, 0, 0, 0, 0, 0];
      status("SpaceMouse: " + (dev.productName || "connected"));
      return dev.productName || "SpaceMouse";
    }
    async function connectSpaceMouse() {
      if (!navigator.hid) throw new Error("WebHID is not available here (use Chrome or Edge)");
      const devices = await navigator.hid.requestDevice({ filters: SPACEMOUSE_FILTERS });
      if (!devices || devices.length === 0) return null;
      return useDevice(devices[0]);
    }
    if (navigator.hid) {
      navigator.hid.addEventListener("disconnect", function (ev) {
        if (ev.device === spacemouse.device) {
          spacemouse.device = null;
          status("SpaceMouse disconnected");
        }
      });
      // a device the participant already allowed reconnects without a gesture
      navigator.hid.getDevices().then(function (devs) {
        const dev = (devs || []).find(isSpaceMouse);
        if (dev && !spacemouse.device) useDevice(dev).catch(function () {});
      }).catch(function () {});
    }

    function stop() {
      stopped = true;
      clearInterval(timer);
      clearTimeout(reconnectTimer);
      if (raf !== null) cancelAnimationFrame(raf);
      unlisten(window);
      for (const w of captured) unlisten(w);
      if (ws) ws.close(1000, "stopped");
    }

    listen(window);
    connect();
    timer = setInterval(tick, 1000 / hz);
    raf = requestAnimationFrame(frame);

    return {
      stop: stop,
      captureFrame: captureFrame,
      connectSpaceMouse: connectSpaceMouse,
      state: readState,
      get sent() {
        return sent;
      },
      get last() {
        return lastMsg;
      },
      get stats() {
        return lastStats;
      },
      heldKeys: function () {
        return Array.from(held);
      },
    };
  }

  /* One SpaceMouse HID input report into state {axes: [6], buttons: [...]}: report 1 =
   * translation x, y, z (int16 little-endian; 12-byte variants also carry rotation), report 2 =
   * rotation rx, ry, rz, report 3 = button bits. Axes are scaled to [-1, 1] (clamped when sent). */
  function parseSpaceMouseReport(reportId, d, state) {
    const n = d.byteLength;
    const s = SPACEMOUSE_FULL_SCALE;
    if (reportId === 1 && n >= 6) {
      for (let i = 0; i < 3; i++) state.axes[i] = d.getInt16(2 * i, true) / s;
      if (n >= 12) for (let i = 0; i < 3; i++) state.axes[3 + i] = d.getInt16(6 + 2 * i, true) / s;
    } else if (reportId === 2 && n >= 6) {
      for (let i = 0; i < 3; i++) state.axes[3 + i] = d.getInt16(2 * i, true) / s;
    } else if (reportId === 3 && n >= 1) {
      const out = [];
      for (let i = 0; i < Math.min(n, MAX_BUTTONS / 8); i++) {
        const byte = d.getUint8(i);
        for (let bit = 0; bit < 8; bit++) out.push(((byte >> bit) & 1) === 1);
      }
      state.buttons = out;
    }
    return state;
  }

  // --- a small live display for the device check
  function render(st, stats, sent) {
    let html = '<div class="di-device">device: <b>' + st.device + "</b>";
    if (st.id) html += " <span class='di-id'>" + escapeHtml(st.id) + "</span>";
    html += "</div>";
    if (st.axes.length) {
      html += '<div class="di-axes">';
      st.axes.forEach(function (a, i) {
        const pct = Math.round(50 + 50 * a);
        html +=
          '<div class="di-axis"><span>a' + i + "</span>" +
          '<span class="di-bar"><span style="left:' + Math.min(pct, 50) + "%;width:" +
          Math.abs(pct - 50) + '%"></span></span><code>' + a.toFixed(2) + "</code></div>";
      });
      html += "</div>";
    }
    html += '<div class="di-buttons">';
    st.buttons.forEach(function (b, i) {
      const v = typeof b === "number" ? b : b ? 1 : 0;
      const label = st.device === "keyboard" ? KEYBOARD_KEYS[i].replace(/^Key/, "") : "b" + i;
      html += '<span class="di-btn' + (v > 0.5 ? " on" : "") + '">' + label + "</span>";
    });
    html += "</div>";
    html += '<div class="di-stats">sent ' + sent;
    if (stats) {
      const dropped = Object.values(stats.dropped || {}).reduce((x, y) => x + y, 0);
      html += " · server got " + stats.received + " · " + Number(stats.rate_hz).toFixed(0) +
        " Hz · dropped " + dropped;
    }
    html += "</div>";
    return html;
  }
  function escapeHtml(s) {
    return String(s).replace(/[&<>"']/g, (c) => "&#" + c.charCodeAt(0) + ";");
  }

  // A page's input, as the participant's and the demonstrator's live pages set it up: the
  // websocket at `path` (ws: or wss: as the page), the live display in #live, the status line
  // in #input-status, and the #spacemouse button (disabled without WebHID). Returns the handle.
  function startPage(path) {
    const $ = (id) => document.getElementById(id);
    const wsUrl = (location.protocol === "https:" ? "wss://" : "ws://") + location.host + path;
    const statusEl = $("input-status");
    const input = start({
      url: wsUrl,
      hz: 100,
      display: $("live"),
      onStatus: (t) => {
        if (statusEl) statusEl.textContent = t;
      },
    });
    const sm = $("spacemouse");
    if (sm) {
      if (!navigator.hid) {
        sm.disabled = true;
        sm.title = "WebHID needs Chrome or Edge";
      }
      sm.addEventListener("click", () => {
        input.connectSpaceMouse().then(
          (name) => statusEl && (statusEl.textContent = name ? "SpaceMouse: " + name : "no SpaceMouse chosen"),
          (err) => statusEl && (statusEl.textContent = "SpaceMouse: " + err.message),
        );
        sm.blur();
      });
    }
    return input;
  }

  // The live view of a page: the #viewer iframe gets `src` on the first call only (once the
  // server says the viewer runs), the keys are captured inside it, and #view-wait hides when it
  // has loaded. Returns the function to call.
  function viewLoader(src, input) {
    const iframe = document.getElementById("viewer");
    let loaded = false;
    return function loadView() {
      if (!iframe || loaded || !src) return;
      loaded = true;
      iframe.src = src;
      if (input) input.captureFrame(iframe);
      iframe.addEventListener("load", () => {
        const wait = document.getElementById("view-wait");
        if (wait) wait.hidden = true;
      });
    };
  }

  window.DiscoInput = {
    start: start,
    startPage: startPage,
    viewLoader: viewLoader,
    parseSpaceMouseReport: parseSpaceMouseReport,
    KEYBOARD_KEYS: KEYBOARD_KEYS.slice(),
  };
})();
