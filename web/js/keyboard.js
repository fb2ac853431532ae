// The space bar is E-STOP anywhere on the page except in a text box (where a space is typed):
// a text, number, search... input, a textarea or an editable element. It never clicks a
// focused button (Run!): the key is swallowed on both key events.

// Input types that take typed text (a checkbox, radio or button does not).
const TEXT_INPUTS = new Set(["text", "number", "search", "email", "password", "url", "tel", "date", "time", "datetime-local", "month", "week"]);

export function isTextBox(target) {
  if (!target || !target.tagName) return false;
  if (target.isContentEditable || target.tagName === "TEXTAREA") return true;
  return target.tagName === "INPUT" && TEXT_INPUTS.has(target.type);
}

export function bindEstopKey(estop) {
  const onKey = (e) => {
    if (e.code !== "Space" && e.key !== " ") return;
    if (isTextBox(e.target)) return;
    e.preventDefault();
    e.stopPropagation();
    if (e.type === "keydown" && !e.repeat) estop();
  };
  window.addEventListener("keydown", onKey, true);
  window.addEventListener("keyup", onKey, true);
}
