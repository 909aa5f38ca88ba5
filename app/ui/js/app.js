// The review page: sign in, pick a project, the queue, the frame view, the project page.
// Routes (location.hash): #/ sign in · #/projects · #/p/ID/queue · #/p/ID/item/ITEM · #/p/ID/project

import { api, clearKey, getKey, loadConfig, setKey, setUnauthorizedHandler } from "./api.js";
import { classLut, classNames } from "./colors.js";
import { el, fmt } from "./dom.js";
import { ProjectView } from "./project.js";
import { FrameView } from "./viewer.js";

const $ = (sel) => document.querySelector(sel);

const state = {
  view: null,          // the active view object (has close(), maybe onKey())
  frameView: null,     // kept per project: one WebGL context for all items
  projects: new Map(),
  legends: new Map(),
  queue: [],           // the last queue page (priority order)
  queuePid: null,
  cursor: 0,
  signinMessage: "",
};

export function toast(text) {
  const t = $("#toast");
  t.textContent = text;
  t.classList.remove("hidden");
  clearTimeout(toast.timer);
  toast.timer = setTimeout(() => t.classList.add("hidden"), 2500);
}

function go(hash) { if (location.hash !== hash) location.hash = hash; else route(); }

function leaveView() {
  if (state.view && state.view.close) state.view.close();
  state.view = null;
}

function nav(pid) {
  const p = state.projects.get(pid);
  $("#nav").replaceChildren(
    el("a", { href: "#/projects" }, "projects"),
    ...(pid ? [el("span", { class: "sep" }, "›"), el("span", { class: "project-name" }, p ? p.name : `project ${pid}`),
      el("a", { href: `#/p/${pid}/queue`, id: "nav-queue" }, "queue"),
      el("a", { href: `#/p/${pid}/project`, id: "nav-project" }, "project page")] : []),
    el("button", { id: "signout", onclick: () => { leaveView(); clearKey(); go("#/"); } }, "sign out"));
}

// ---------------------------------------------------------------- sign in
function signIn() {
  leaveView();
  $("#nav").replaceChildren();
  const input = el("input", { id: "api-key", type: "password", autocomplete: "off", spellcheck: "false",
    placeholder: "ck_…", "aria-label": "API key" });
  const msg = el("p", { id: "signin-error", class: "error", role: "alert" }, state.signinMessage);
  state.signinMessage = "";
  const submit = async (e) => {
    e.preventDefault();
    const key = input.value.trim();
    if (!key) { msg.textContent = "Paste your API key first."; return; }
    try {
      await api("/projects", { key });
    } catch (err) {
      msg.textContent = err.status === 401
        ? "This API key was not accepted: it is wrong, or it has been revoked. Ask an admin for a valid key."
        : `Could not sign in: ${err.message}`;
      return;
    }
    setKey(key);
    go("#/projects");
  };
  $("#view").replaceChildren(el("form", { class: "signin panel", id: "signin", onsubmit: submit },
    el("h2", {}, "Sign in"),
    el("p", {}, "Paste your Concord API key. It stays in this browser tab only (sessionStorage) and is sent as the key header."),
    input, el("button", { type: "submit", class: "primary", id: "signin-button" }, "Sign in"), msg));
  input.focus();
}

// ---------------------------------------------------------------- projects
async function projects() {
  leaveView();
  nav(null);
  const list = await api("/projects");
  const items = list.items ?? list;
  state.projects = new Map(items.map((p) => [p.id, p]));
  const rows = items.map((p) => el("li", {}, el("a", { href: `#/p/${p.id}/queue`, class: "project", "data-project": String(p.id) },
    `${p.name}`), el("span", { class: "hint" }, ` · ${p.class_map_name} · θ ${p.theta}`)));
  $("#view").replaceChildren(el("div", { class: "panel", id: "projects" }, el("h2", {}, "Projects"),
    el("p", { class: "hint" }, "1–9 open a project"),
    items.length ? el("ol", {}, ...rows) : el("p", {}, "This key sees no projects.")));
  state.view = {
    close() {},
    onKey(e) {
      const i = Number(e.key) - 1;
      if (!(i >= 0 && i < Math.min(9, items.length))) return false;
      go(`#/p/${items[i].id}/queue`);
      return true;
    },
  };
}

async function ensureProject(pid) {
  if (!state.projects.has(pid)) state.projects.set(pid, await api(`/projects/${pid}`));
  if (!state.legends.has(pid)) {
    const legend = await api(`/projects/${pid}/classes`);
    state.legends.set(pid, { legend, lut: classLut(legend), names: classNames(legend) });
  }
  return state.legends.get(pid);
}

// ---------------------------------------------------------------- queue
async function loadQueue(pid) {
  const page = await api(`/projects/${pid}/review-queue?limit=200`);
  state.queue = page.items;
  state.queuePid = pid;
  state.cursor = Math.min(state.cursor, Math.max(0, state.queue.length - 1));
}

async function queue(pid) {
  leaveView();
  await ensureProject(pid);
  nav(pid);
  await loadQueue(pid);
  const render = () => {
    const rows = state.queue.map((it, i) => {
      const s = it.stats || {};
      return el("tr", { class: i === state.cursor ? "current" : "", "data-item": String(it.id),
        onclick: () => { state.cursor = i; go(`#/p/${pid}/item/${it.id}`); } },
      el("td", {}, String(i + 1)), el("td", {}, fmt(it.priority)), el("td", {}, fmt(s.mean_confidence)),
      el("td", {}, fmt(s.disagreement)), el("td", {}, fmt(s.coverage)), el("td", {}, fmt(s.rare_fraction)),
      el("td", {}, it.frame_name), el("td", {}, String(it.sequence_id)),
      el("td", {}, it.status === "claimed" ? "claimed by you" : it.status));
    });
    $("#view").replaceChildren(el("div", { class: "panel", id: "queue" },
      el("h2", {}, `Review queue (${state.queue.length})`),
      el("p", { class: "hint" }, "Most doubtful first. j/k move · Enter open · p project page"),
      state.queue.length ? el("table", { class: "queue" },
        el("tr", {}, ...["#", "priority", "mean c", "teacher disagreement", "coverage at θ", "rare classes", "frame", "sequence", "status"]
          .map((h) => el("th", {}, h))), ...rows) : el("p", { id: "queue-empty" }, "Nothing to review.")));
    $("#queue tr.current")?.scrollIntoView({ block: "nearest" });
  };
  render();
  state.view = {
    close() {},
    onKey(e) {
      if (e.key === "j" || e.key === "ArrowDown") { state.cursor = Math.min(state.queue.length - 1, state.cursor + 1); render(); return true; }
      if (e.key === "k" || e.key === "ArrowUp") { state.cursor = Math.max(0, state.cursor - 1); render(); return true; }
      if (e.key === "Enter" && state.queue[state.cursor]) { go(`#/p/${pid}/item/${state.queue[state.cursor].id}`); return true; }
      if (e.key === "p") { go(`#/p/${pid}/project`); return true; }
      return false;
    },
  };
}

// ---------------------------------------------------------------- frame view
async function item(pid, itemId) {
  const legend = await ensureProject(pid);
  nav(pid);
  if (state.queuePid !== pid) await loadQueue(pid);
  let idx = state.queue.findIndex((q) => q.id === itemId);
  let it = state.queue[idx];
  if (!it) { it = await api(`/review-items/${itemId}`); idx = -1; }
  else state.cursor = idx;
  if (state.view && state.view !== state.frameView) leaveView();
  if (!state.frameView || state.frameView.ctx.projectId !== pid) {
    state.frameView = new FrameView(el("div", { id: "frame-root" }), {
      projectId: pid, ...legend, toast,
      onNext: () => step(pid, +1), onPrev: () => step(pid, -1), onQueue: () => go(`#/p/${pid}/queue`),
      onDecided: (done) => afterDecision(pid, done),
    });
  }
  // one FrameView (one WebGL context) per project, re-attached when the reviewer comes back
  if (!document.contains(state.frameView.root)) $("#view").replaceChildren(state.frameView.root);
  state.view = state.frameView;
  await state.frameView.open(it);
}

function step(pid, d) {
  const i = state.cursor + d;
  if (i < 0 || i >= state.queue.length) { toast(d > 0 ? "last item of the queue" : "first item of the queue"); return; }
  state.cursor = i;
  go(`#/p/${pid}/item/${state.queue[i].id}`);
}

async function afterDecision(pid, done) {
  state.queue = state.queue.filter((q) => q.id !== done.id);
  if (!state.queue.length) await loadQueue(pid);
  if (!state.queue.length) { go(`#/p/${pid}/queue`); return; }
  state.cursor = Math.min(state.cursor, state.queue.length - 1);
  go(`#/p/${pid}/item/${state.queue[state.cursor].id}`);
}

async function projectPage(pid) {
  leaveView();
  await ensureProject(pid);
  nav(pid);
  const root = el("div", {});
  $("#view").replaceChildren(root);
  const v = new ProjectView(root, pid);
  state.view = { close: () => v.close(), onKey: (e) => (e.key === "q" ? (go(`#/p/${pid}/queue`), true) : false) };
  await v.open();
}

// ---------------------------------------------------------------- routing
async function route() {
  const h = location.hash || "#/";
  if (!getKey()) { if (h !== "#/") history.replaceState(null, "", "#/"); signIn(); return; }
  try {
    let m;
    if ((m = h.match(/^#\/p\/(\d+)\/item\/(\d+)$/))) return await item(Number(m[1]), Number(m[2]));
    if (state.view === state.frameView) leaveView();
    if ((m = h.match(/^#\/p\/(\d+)\/queue$/))) return await queue(Number(m[1]));
    if ((m = h.match(/^#\/p\/(\d+)\/project$/))) return await projectPage(Number(m[1]));
    if (h === "#/projects") return await projects();
    go("#/projects");
  } catch (e) {
    if (e.status === 401) return;
    $("#view").replaceChildren(el("div", { class: "panel error", id: "route-error", role: "alert" }, e.message));
  }
}

document.addEventListener("keydown", (e) => {
  const t = e.target;
  if (t instanceof HTMLInputElement && t.type !== "range") return;
  if (t instanceof HTMLTextAreaElement) return;
  if (state.view && state.view.onKey && state.view.onKey(e)) e.preventDefault();
});
window.addEventListener("pagehide", () => leaveView());
window.addEventListener("hashchange", route);

setUnauthorizedHandler(() => {
  if (!getKey()) return;
  leaveView();
  clearKey();
  state.signinMessage = "Your API key was rejected: it is wrong or has been revoked. Sign in with a valid key.";
  go("#/");
});

window.concord = { state };
loadConfig().then(route);
