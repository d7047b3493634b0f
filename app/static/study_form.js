/* disco-study admin study form: the copilot parameter fields show the chosen task's preset. */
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
        if (blank) blank.textContent = "preset (" + preset[name] + ")";
      } else {
        field.placeholder = preset[name];
      }
    });
  }
  task.addEventListener("change", show);
  show();
})();
