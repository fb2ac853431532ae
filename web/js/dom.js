// Small DOM helpers shared by the panels: a query, an element builder, the toast, a status line.

export const $ = (sel) => document.querySelector(sel);

/** `el("td", {className: "x"}, "text", child)`: an element with properties and children. */
export function el(tag, props = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(props)) {
    if (k === "dataset") Object.assign(node.dataset, v);
    else if (k in node) node[k] = v;
    else node.setAttribute(k, v);
  }
  node.append(...children.filter((c) => c !== null && c !== undefined));
  return node;
}

let toastTimer = null;

/** A message at the top of the page; errors stay 6 s, confirmations 2.5 s. */
export function toast(message, kind = "error") {
  const box = $("#toast");
  box.textContent = message;
  box.className = `toast show ${kind}`;
  clearTimeout(toastTimer);
  toastTimer = setTimeout(() => (box.className = "toast"), kind === "error" ? 6000 : 2500);
}

/** A card's status line: kind is ok, error or pending. */
export function setStatus(sel, text, kind = "ok") {
  const line = $(sel);
  line.textContent = text;
  line.className = `status ${kind}`;
}

/** A name as people read it: lqr_observer → "lqr observer". */
export const human = (name) => String(name ?? "").replaceAll("_", " ");
