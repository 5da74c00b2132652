// The top bar every page shares, and the shell of each page: the brand, the page links (one list) and the
// Token… and E-STOP ALL buttons rendered into each page's <header class="topbar" data-current=…>; the token
// (fragment, storage, dialog), notices, the API client and `run()`.
//
// PageShell is that shell; the dashboard (main.js) stops cars over its viewer websocket and REST at once and
// wires E-STOP ALL itself. RestPage adds E-STOP ALL over REST (button and space bar) for the pages without a
// live connection (sessions, models, runs, studies).

import { ApiClient, AuthError } from "./api.js";
import { TokenPrompt, TokenStore } from "./auth.js";
import { isEstopKey } from "./driving.js";
import { Notices } from "./notices.js";

/** The pages, in the order the nav shows them. `id` is what a page's top bar names in data-current. */
export const PAGES = Object.freeze([
  { id: "cars", href: "./", label: "Cars" },
  { id: "sessions", href: "sessions.html", label: "Sessions" },
  { id: "models", href: "models.html", label: "Models" },
  { id: "runs", href: "runs.html", label: "Runs" },
  { id: "studies", href: "studies.html", label: "Studies" },
]);

/** Fill the nav with one link per page; the page named by its data-current gets aria-current="page". */
export function renderNav(nav = document.querySelector('[data-testid="topbar-nav"]')) {
  if (!nav) throw new Error("topbar: the page has no [data-testid=topbar-nav] element");
  const current = nav.dataset.current;
  if (!PAGES.some((p) => p.id === current)) throw new Error(`topbar: unknown current page ${current}`);
  nav.replaceChildren(
    ...PAGES.map((p) => {
      const a = document.createElement("a");
      a.href = p.href;
      a.textContent = p.label;
      a.dataset.testid = `nav-${p.id}`;
      if (p.id === current) a.setAttribute("aria-current", "page");
      return a;
    }),
  );
  return nav;
}

// Constant markup (no data in it) around what a page's header holds of its own (the dashboard's status).
const TOPBAR_START = `<h1 class="brand">drivelab</h1>
  <nav class="topbar-nav" data-testid="topbar-nav" aria-label="Pages"></nav>`;
const TOPBAR_SPACER = `<span class="topbar-spacer"></span>`;
const TOPBAR_END = `<button type="button" class="btn btn-ghost" data-testid="change-token">Token…</button>
  <button type="button" class="btn btn-estop-all" data-testid="estop-all"
          aria-keyshortcuts="Space">E-STOP ALL <kbd>Space</kbd></button>`;

/**
 * Render the page's top bar into its <header class="topbar" data-current=…>: brand and nav first, then what
 * the header already holds, then Token… and E-STOP ALL at the right (a page's own items take the free space
 * themselves, as the dashboard's status does; without any, a spacer does).
 */
export function renderTopbar(header = document.querySelector("header.topbar")) {
  if (!header) throw new Error("topbar: the page has no <header class=topbar>");
  const own = header.childElementCount > 0;
  header.insertAdjacentHTML("afterbegin", TOPBAR_START);
  header.insertAdjacentHTML("beforeend", own ? TOPBAR_END : TOPBAR_SPACER + TOPBAR_END);
  const nav = header.querySelector('[data-testid="topbar-nav"]');
  nav.dataset.current = header.dataset.current;
  return renderNav(nav);
}

const $ = (testid) => document.querySelector(`[data-testid="${testid}"]`);

/**
 * What every page needs: its top bar and token dialog (rendered on construction, so the page finds them),
 * the token, notices, the API client and `run()` that shows a failed call. `onToken` is called once a token
 * is there (at start, and after the operator entered a new one).
 */
export class PageShell {
  constructor({ onToken }) {
    renderTopbar();
    this.tokens = new TokenStore();
    this.prompt = TokenPrompt.inPage();
    this.notices = new Notices($("notices"));
    this.api = new ApiClient(() => this.tokens.get());
    this.onToken = onToken;
    this.asking = false;
  }

  start() {
    this.tokens.adoptFromLocation();
    $("change-token").addEventListener("click", () => this.askForToken(""));
    if (this.tokens.get()) this.onToken();
    else this.askForToken("");
  }

  async askForToken(reason) {
    if (this.asking) return;
    this.asking = true;
    try {
      this.tokens.set(await this.prompt.ask(reason));
    } finally {
      this.asking = false;
    }
    this.onToken();
  }

  /** Run a REST call; a failure is shown to the operator (a 401 asks for the token), then rethrown. An abort
   * (a request superseded by a newer one) is passed on without a notice. */
  async run(call) {
    try {
      return await call();
    } catch (err) {
      if (err.name === "AbortError") throw err;
      this.notices.error(err.message);
      if (err instanceof AuthError) this.askForToken("The server refused the token.");
      throw err;
    }
  }
}

/** A page without a live connection: PageShell and E-STOP ALL over REST (button and space bar). */
export class RestPage extends PageShell {
  start() {
    $("estop-all").addEventListener("click", () => this.estopAll("button"));
    // As on the dashboard: the space bar stops every car, wherever the focus is (also in a field).
    window.addEventListener(
      "keydown",
      (event) => {
        if (!isEstopKey(event)) return;
        event.preventDefault();
        event.stopPropagation();
        if (!event.repeat) this.estopAll("space bar");
      },
      { capture: true },
    );
    window.addEventListener("keyup", (event) => {
      if (isEstopKey(event)) event.preventDefault(); // a focused button would "click" on release
    }, { capture: true });
    super.start();
  }

  /** E-stop every car the server knows, over REST (these pages have no viewer websocket). */
  async estopAll(source) {
    let cars;
    try {
      cars = await this.run(() => this.api.listCars());
    } catch {
      return;
    }
    if (cars.length === 0) {
      this.notices.info("E-STOP: no cars to stop");
      return;
    }
    const results = await Promise.allSettled(cars.map((car) => this.run(() => this.api.estop(car.car_id))));
    const stopped = results.filter((r) => r.status === "fulfilled").length;
    this.notices.info(`E-STOP (${source}): ${stopped} of ${cars.length} cars acked`);
  }
}
