/* disco-study admin study form: the copilot parameter fields show the chosen task's preset,
   and each checkpoint choice offers only the chosen task's registered checkpoints. */
(function () {
  "use strict";

  const form = document.querySelector("form[data-presets]");
  if (!form) return;
  const presets = JSON.parse(form.dataset.presets);
  const task = form.querySelector("select[name=task]");
  function show() {
    const preset = presets[task.value];
    if (!preset) return;
    Object.keys(preset).forEach(function (name) {
      const field = form.querySelector("[name=" + name + "]");
      if (!field) return;
      if (field.tagName === "SELECT") {
        const blank = field.querySelector("option[value='']");
        const word = field.dataset.blank || "preset";
        if (blank) blank.textContent = word + " (" + preset[name] + ")";
      } else {
        field.placeholder = preset[name];
      }
    });
    form.querySelectorAll("select.checkpoint").forEach(function (select) {
      select.querySelectorAll("option[data-task]").forEach(function (option) {
        const fits = option.dataset.task === task.value;
        option.hidden = !fits;
        option.disabled = !fits;
        if (!fits && option.selected) select.value = "";
      });
    });
  }
  task.addEventListener("change", show);
  show();
})();
