// A searchable list of behaviors in a modal dialog: the keyboard path for moving an action
// (and for choosing the behavior to merge). Resolves with the chosen option, or null.
import { h } from "../dom.js";

/**
 * @param {string} title what is being chosen, e.g. "Move action 12 to…"
 * @param {{label: string, detail: string, value: object}[]} options
 */
export function pick(title, options) {
  return new Promise((resolve) => {
    const search = h("input", {
      type: "search",
      class: "picker-search",
      "aria-label": "Find a behavior by name or skill",
      placeholder: "Type to find a behavior…",
      autocomplete: "off",
    });
    const list = h("ul", { class: "picker-list", role: "listbox", "aria-label": title });
    const cancel = h("button", { type: "button" }, "Cancel");
    const dialog = h(
      "dialog",
      { class: "picker", "aria-label": title },
      h("h2", {}, title),
      search,
      list,
      h("p", { class: "muted picker-help" }, "↑/↓ to choose, Enter to pick, Esc to cancel."),
      cancel,
    );
    let done = false;
    const finish = (value) => {
      if (done) return;
      done = true;
      dialog.close();
      dialog.remove();
      resolve(value);
    };
    const fill = () => {
      const q = search.value.trim().toLowerCase();
      list.replaceChildren();
      for (const o of options) {
        if (q && !`${o.label} ${o.detail}`.toLowerCase().includes(q)) continue;
        const item = h(
          "li",
          { role: "option", tabindex: -1, class: "picker-option", "aria-selected": "false" },
          h("span", { class: "picker-label" }, o.label),
          h("span", { class: "muted" }, o.detail),
        );
        item.addEventListener("click", () => finish(o.value));
        item.addEventListener("keydown", (ev) => {
          if (ev.key === "Enter" || ev.key === " ") {
            ev.preventDefault();
            finish(o.value);
          }
        });
        list.append(item);
      }
      if (!list.children.length) list.append(h("li", { class: "muted" }, "No behavior matches."));
    };
    const items = () => [...list.querySelectorAll(".picker-option")];
    const focusAt = (i) => {
      const all = items();
      if (!all.length) return;
      const k = Math.max(0, Math.min(all.length - 1, i));
      for (const [j, el] of all.entries()) el.setAttribute("aria-selected", String(j === k));
      all[k].focus();
    };
    search.addEventListener("input", fill);
    search.addEventListener("keydown", (ev) => {
      if (ev.key === "ArrowDown") {
        ev.preventDefault();
        focusAt(0);
      } else if (ev.key === "Enter") {
        ev.preventDefault();
        const first = items()[0];
        if (first) first.click();
      }
    });
    list.addEventListener("keydown", (ev) => {
      const all = items();
      const i = all.indexOf(document.activeElement);
      if (ev.key === "ArrowDown") {
        ev.preventDefault();
        focusAt(i + 1);
      } else if (ev.key === "ArrowUp") {
        ev.preventDefault();
        if (i <= 0) search.focus();
        else focusAt(i - 1);
      }
    });
    cancel.addEventListener("click", () => finish(null));
    dialog.addEventListener("cancel", (ev) => {
      ev.preventDefault();
      finish(null);
    });
    fill();
    document.body.append(dialog);
    dialog.showModal();
    search.focus();
  });
}
