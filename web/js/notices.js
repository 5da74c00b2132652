// Operator-visible errors and notices: nothing fails silently. Repeats of one message are folded
// into a counter; errors stay until dismissed, notices fade after a few seconds.

const NOTICE_TTL_MS = 6000;
const MAX_NOTICES = 6;

export class Notices {
  constructor(region) {
    this.region = region;
    this.byText = new Map();
  }

  error(text) {
    console.error(`drivelab: ${text}`);
    this.show(text, "error");
  }

  info(text) {
    this.show(text, "info");
  }

  show(text, level) {
    const existing = this.byText.get(text);
    if (existing) {
      existing.count += 1;
      existing.counter.textContent = `×${existing.count}`;
      this.region.prepend(existing.element);
      return;
    }
    const element = document.createElement("div");
    element.className = `notice notice-${level}`;
    element.dataset.testid = level === "error" ? "error-notice" : "info-notice";
    element.setAttribute("role", level === "error" ? "alert" : "status");
    const message = document.createElement("span");
    message.textContent = text;
    const counter = document.createElement("span");
    counter.className = "notice-count";
    const close = document.createElement("button");
    close.type = "button";
    close.className = "notice-close";
    close.setAttribute("aria-label", "Dismiss");
    close.textContent = "×";
    element.append(message, counter, close);
    const entry = { element, counter, count: 1 };
    const remove = () => {
      element.remove();
      this.byText.delete(text);
    };
    close.addEventListener("click", remove);
    if (level !== "error") setTimeout(remove, NOTICE_TTL_MS);
    this.byText.set(text, entry);
    this.region.prepend(element);
    while (this.region.children.length > MAX_NOTICES) {
      const last = this.region.lastElementChild;
      for (const [key, value] of this.byText) if (value.element === last) this.byText.delete(key);
      last.remove();
    }
  }
}
