// DOM helpers that only ever create text nodes from data: every server or user string is shown
// through textContent, never parsed as markup, so escaping is by construction.

/** `el("td", {class: "x"}, "text", child)`: strings become text nodes. */
export function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k.startsWith("on")) throw new Error("no inline handlers; use addEventListener");
    node.setAttribute(k, String(v));
  }
  for (const c of children) node.append(typeof c === "string" || typeof c === "number" ? document.createTextNode(String(c)) : c);
  return node;
}

export function setText(node, text) {
  node.textContent = text == null ? "" : String(text);
}

/** Replaces a node's children. */
export function fill(node, ...children) {
  node.replaceChildren(...children);
}

export function byId(id) {
  return document.getElementById(id);
}

/** A two-column table of [label, value] rows. */
export function table(rows) {
  return el("table", {}, ...rows.map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, v))));
}

/** The page's status line (`#message`): `text`, in the error style when `isError`. */
export function message(text, isError = false) {
  const m = byId("message");
  setText(m, text);
  m.classList.toggle("error", isError);
}
