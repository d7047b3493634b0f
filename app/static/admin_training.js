/* disco-study admin training page: the form shows the chosen set's shipped recipe; the jobs in
   flight refresh every 2 s from /api/admin/training/{id} (status, step, loss curve, paused). */
(function () {
  "use strict";

  const form = document.getElementById("new-job");
  if (form) {
    const defaults = JSON.parse(form.dataset.defaults);
    const set = form.querySelector("#set_id");
    const policy = form.querySelector("#policy");
    const size = form.querySelector("#size");
    const widths = form.querySelector("#widths");
    const steps = form.querySelector("#steps");
    const predDefault = form.querySelector("#prediction-default");
    const hint = form.querySelector("#recipe-hint");
    const show = function () {
      const opt = set.options[set.selectedIndex];
      const task = opt ? opt.dataset.task : null;
      const r = task && defaults.recipes[task] ? defaults.recipes[task][policy.value] : null;
      widths.hidden = size.value !== "custom";
      if (!r) return;
      steps.placeholder = r.steps;
      predDefault.textContent = "the shipped recipe's (" + r.prediction_type + ")";
      const net = defaults.sizes[policy.value] || {};
      hint.textContent = "Shipped recipe for " + task + " · " + policy.value + ": " + r.steps +
        " steps, prediction " + r.prediction_type + ", network small (" + (net.small || "") +
        "); medium is (" + (net.medium || "") + ").";
    };
    [set, policy, size].forEach((el) => el.addEventListener("change", show));
    show();
  }

  const rows = Array.from(document.querySelectorAll("tr[data-job]"));
  const active = (row) => ["queued", "running"].includes(row.dataset.status);
  function fmt(v, digits) {
    return Number(v).toPrecision(digits).replace(/\.?0+(e|$)/, "$1");
  }
  function update(row, j) {
    row.dataset.status = j.status;
    const status = row.querySelector(".job-status");
    status.textContent = j.status_text;
    if (j.error) {
      const err = document.createElement("div");
      err.className = "error job-error";
      err.textContent = j.error;
      status.appendChild(err);
    }
    row.querySelector(".job-steps").textContent = j.step + " / " + j.total_steps;
    row.querySelector(".job-timing").textContent = j.timing_text;
    row.querySelector(".curve polyline").setAttribute("points", j.curve);
    row.querySelector(".job-loss-text").textContent =
      j.final_loss === null ? "–" : fmt(j.final_loss, 4) + (j.loss_range ? " (from " + fmt(j.loss_range[1], 3) + ")" : "");
    row.querySelector(".job-paused").textContent = Math.round(j.paused_s) + " s";
    const result = row.querySelector(".job-result");
    result.textContent = j.checkpoint_id && j.kind === "train" ? "checkpoint " + j.checkpoint_id + " " : "";
    if (j.checkpoint_file) {
      const [folder, name] = j.checkpoint_file.split("/");
      [folder + "/", name].forEach(function (text, i) {
        if (i) result.appendChild(document.createElement("br"));
        const code = document.createElement("code");
        code.className = "file";
        code.textContent = text;
        result.appendChild(code);
      });
    }
    if (!active(row) || j.cancel_requested) {
      const cancel = row.querySelector(".job-cancel");
      if (cancel) cancel.remove();
    }
  }
  function poll() {
    rows.filter(active).forEach(function (row) {
      fetch("/api/admin/training/" + row.dataset.job, { headers: { accept: "application/json" } })
        .then((r) => (r.ok ? r.json() : null))
        .then((j) => j && update(row, j))
        .catch(() => {});
    });
  }
  if (rows.some(active)) setInterval(poll, 2000);
})();
