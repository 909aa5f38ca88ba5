// The frame view: one review item in 3D, colour modes, hover, selection and corrections,
// the lease (claimed on open, renewed while open, released on leave), the decisions.

import { api, parseFrame } from "./api.js";
import { GREY, SELECTED, confidenceColor, confidenceLut, cssRgb, votesColor } from "./colors.js";
import { el, fmt, svgEl } from "./dom.js";
import { LabelEdits } from "./edits.js";
import { PointRenderer } from "./renderer.js";
import { pointAt, selectBox, selectBrush, selectLasso } from "./select.js";

export const MODES = ["class", "confidence", "votes", "human"];
const MODE_NAMES = { class: "pseudo-label", confidence: "confidence c", votes: "teacher votes", human: "human label" };
const TOOLS = ["orbit", "box", "lasso", "brush"];

export class FrameView {
  /** ctx: {projectId, legend, lut, names, onNext, onPrev, onDecided, onQueue, toast} */
  constructor(root, ctx) {
    this.ctx = ctx;
    this.root = root;
    this.mode = "class";
    this.tool = "orbit";
    this.surfaceOnly = true;
    this.brushRadius = 18;
    this.leased = false;
    this.readOnly = false;
    this.decided = false;
    this.acceptArmed = false;
    this.timer = null;
    this._build();
    this.renderer = new PointRenderer(this.canvas);
    this._bindMouse();
  }

  // ---------------------------------------------------------------- layout
  _build() {
    this.canvas = el("canvas", { id: "cloud", tabindex: "0" });
    this.tooltip = el("div", { id: "tooltip", class: "tooltip hidden" });
    this.overlay = svgEl("svg");
    this.overlay.id = "overlay";
    this.banner = el("div", { id: "banner", class: "banner hidden", role: "alert" });
    this.info = el("div", { id: "item-info", class: "panel" });
    this.modeBar = el("div", { id: "modes", class: "buttons" });
    for (const [i, m] of MODES.entries())
      this.modeBar.append(el("button", { "data-mode": m, title: `key ${i + 1}`, onclick: () => this.setMode(m) }, `${i + 1} ${MODE_NAMES[m]}`));
    this.theta = el("input", { id: "theta", type: "range", min: "0", max: "1", step: "0.01", value: "0.5" });
    this.theta.addEventListener("input", () => { this.thetaLabel.textContent = fmt(this.theta.value, 2); this.recolour(); });
    this.thetaLabel = el("span", { id: "theta-value" });
    this.thetaRow = el("div", { id: "theta-row", class: "row" }, el("label", { for: "theta" }, "θ "), this.theta, this.thetaLabel,
      el("span", { class: "hint" }, " grey: c < θ, would become don't-care"));
    this.modeKey = el("div", { id: "mode-key" });
    this.toolBar = el("div", { id: "tools", class: "buttons" });
    const toolKeys = { orbit: "o", box: "b", lasso: "l", brush: "p" };
    for (const t of TOOLS)
      this.toolBar.append(el("button", { "data-tool": t, title: `key ${toolKeys[t]}`, onclick: () => this.setTool(t) }, `${toolKeys[t]} ${t}`));
    this.depthBtn = el("button", { id: "depth-mode", title: "key x", onclick: () => this.toggleDepth() });
    this.nearBtn = el("button", { id: "neighbours", title: "key n", onclick: () => this.toggleNeighbours() });
    this.toolBar.append(this.depthBtn, this.nearBtn);
    this.legend = el("div", { id: "legend", class: "legend" });
    this.selInfo = el("div", { id: "selection-info", class: "hint" });
    this.actions = el("div", { id: "actions", class: "buttons" },
      el("button", { id: "undo", title: "Ctrl+Z", onclick: () => this.undo() }, "undo"),
      el("button", { id: "redo", title: "Ctrl+Y", onclick: () => this.redo() }, "redo"),
      el("button", { id: "submit", class: "primary", title: "key s", onclick: () => this.decide("correct") }, "s submit correction"),
      el("button", { id: "accept", class: "good", title: "key a", onclick: () => this.decide("accept") }, "a accept"),
      el("button", { id: "reject", class: "bad", title: "key r", onclick: () => this.decide("reject") }, "r reject"));
    this.status = el("div", { id: "frame-status", class: "hint" });
    const side = el("aside", { class: "side" }, this.info, el("h3", {}, "Colour"), this.modeBar, this.thetaRow, this.modeKey,
      el("h3", {}, "Select"), this.toolBar, this.selInfo,
      el("h3", {}, "Classes (click to assign the selection)"), this.legend, this.actions, this.status,
      el("p", { class: "hint keys" }, "j/k next/previous · a accept · r reject · s submit · 1–4 or c colour · t top-down · v reset view · " +
        "b box · l lasso · p brush · o orbit · x depth · n neighbours · Esc clear · Ctrl+Z/Y undo/redo · -/= θ · q queue"));
    const wrap = el("div", { class: "canvas-wrap", id: "canvas-wrap" }, this.canvas, this.overlay, this.tooltip, this.banner);
    this.root.replaceChildren(el("div", { class: "frame-view" }, wrap, side));
    this.wrap = wrap;
  }

  showBanner(text, kind = "error") {
    this.banner.textContent = text;
    this.banner.className = `banner ${kind}`;
  }
  hideBanner() { this.banner.className = "banner hidden"; }

  // ---------------------------------------------------------------- open / close
  async open(item) {
    const t0 = (this._t0 = performance.now());
    this.close();
    this.item = item;
    this.decided = false;
    this.readOnly = false;
    this.acceptArmed = false;
    this.hideBanner();
    this.wrap.removeAttribute("data-ready");
    this.wrap.removeAttribute("data-claim");
    this.status.textContent = "loading…";
    const frameReq = api(`/review-items/${item.id}/viewer-frame`);
    const claim = this._claim(item.id);
    const buf = await frameReq;
    const t1 = performance.now();
    const { header, arrays } = parseFrame(buf);
    this.header = header;
    this.arrays = arrays;
    this.n = header.point_count;
    this.T = header.n_teachers;
    this.edits = new LabelEdits(arrays.label);
    this.sel = new Uint8Array(this.n);
    this.selCount = 0;
    this.rgba = new Uint8Array(this.n * 4);
    this.theta.value = String(header.theta);
    this.thetaLabel.textContent = fmt(header.theta, 2);
    this.renderer.setPoints(arrays.xyz);
    if (!arrays.human && this.mode === "human") this.mode = "class";
    this.recolour(true);
    const t2 = performance.now();
    this.renderer.draw(true);
    const t3 = performance.now();
    this.timing = { fetch_ms: t1 - t0, prepare_ms: t2 - t1, first_draw_ms: t3 - t2, total_ms: t3 - t0, points: this.n };
    (window.concordTimings ||= []).push({ item: item.id, ...this.timing });
    this.wrap.setAttribute("data-ready", String(item.id));
    this._renderInfo();
    this._renderTools();
    const near = this._loadNeighbours(item.id);
    if (await claim) {
      const every = Math.max(1000, (header.lease_s * 1000) / 3);
      this.timer = setInterval(() => this._renew(), every);
    }
    this.status.textContent = `${this.n.toLocaleString()} points · shown in ${this.timing.total_ms.toFixed(0)} ms`;
    await near;
  }

  /** The neighbouring scans, after the frame is on screen (faint; toggled with n). */
  async _loadNeighbours(id) {
    try {
      const { header, arrays } = parseFrame(await api(`/review-items/${id}/viewer-neighbours`));
      if (this.item?.id !== id) return;
      this.near = arrays.neighbours;
      this.renderer.setNeighbours(arrays.neighbours);
      const m = arrays.neighbours.length / 3;
      this.status.textContent += ` · ${m.toLocaleString()} neighbour points from frames ${header.neighbour_offsets.map((o) => (o > 0 ? `+${o}` : o)).join(" ")}`;
      this.timing.neighbours_ms = performance.now() - this._t0;
      this.wrap.setAttribute("data-neighbours", String(m));
    } catch (e) {
      this.ctx.toast(`neighbouring scans: ${e.message}`);
    }
  }

  async _claim(id) {
    try {
      const out = await api(`/review-items/${id}/claim`, { method: "POST" });
      this.leased = true;
      this.readOnly = false;
      this.leaseUntil = out.lease_expires_at;
      return true;
    } catch (e) {
      this.readOnly = true;
      if (e.status === 409) {
        const until = e.problem.lease_expires_at ? ` until ${new Date(e.problem.lease_expires_at).toLocaleTimeString()}` : "";
        const why = e.problem.decision ? `This frame was already decided (${e.problem.decision}).`
          : `Another reviewer is working on this frame (lease${until}).`;
        this.showBanner(`${why} You can look at it, but not decide it.`, "warn");
      } else {
        this.showBanner(`Could not claim this frame: ${e.message}`);
      }
      this.wrap.setAttribute("data-claim", "refused");
      return false;
    } finally {
      this._renderInfo();
      if (this.leased) this.wrap.setAttribute("data-claim", "held");
    }
  }

  async _renew() {
    if (!this.leased || this.decided) return;
    try {
      const out = await api(`/review-items/${this.item.id}/claim`, { method: "POST" });
      this.leaseUntil = out.lease_expires_at;
      if (this.banner.classList.contains("net")) this.hideBanner();
      this._renderInfo();
    } catch (e) {
      if (e.status === 0) {
        this.showBanner("Connection lost: the lease could not be renewed. Retrying…", "warn net");
        return;
      }
      clearInterval(this.timer);
      this.leased = false;
      this.readOnly = true;
      this.wrap.setAttribute("data-claim", "lost");
      this.showBanner(e.status === 409
        ? "Your lease on this frame expired and another reviewer has claimed it. Your edits cannot be submitted; go back to the queue (q)."
        : `Lease renewal failed: ${e.message}`);
      this._renderInfo();
    }
  }

  /** Give the lease back (on leaving the item or the page). */
  close() {
    clearInterval(this.timer);
    if (this.leased && !this.decided && this.item) {
      api(`/review-items/${this.item.id}/release`, { method: "POST", keepalive: true }).catch(() => {});
    }
    this.leased = false;
  }

  // ---------------------------------------------------------------- info panels
  _renderInfo() {
    const it = this.item, s = it.stats || {}, h = this.header;
    const lease = this.leased ? `held until ${new Date(this.leaseUntil).toLocaleTimeString()}` : this.readOnly ? "read-only" : "–";
    this.info.replaceChildren(
      el("h2", {}, `Frame ${it.frame_name} · sequence ${it.sequence_id}`),
      el("table", { class: "kv" },
        ...[["item", `#${it.id}`], ["priority", fmt(it.priority)], ["mean confidence", fmt(s.mean_confidence)],
          ["teacher disagreement", fmt(s.disagreement)], [`coverage at θ=${h ? fmt(h.theta, 2) : "?"}`, fmt(s.coverage)],
          ["rare classes", fmt(s.rare_fraction)], ["teachers", String(h?.n_teachers ?? s.teachers ?? "?")], ["lease", lease]]
          .map(([k, v]) => el("tr", {}, el("th", {}, k), el("td", {}, v)))));
  }

  _renderTools() {
    for (const b of this.modeBar.children) {
      const m = b.dataset.mode;
      b.classList.toggle("active", m === this.mode);
      b.disabled = (m === "human" && !this.arrays?.human) || (m !== "class" && m !== "human" && !this.arrays?.[m]);
    }
    for (const b of this.toolBar.querySelectorAll("[data-tool]")) b.classList.toggle("active", b.dataset.tool === this.tool);
    this.depthBtn.textContent = this.surfaceOnly ? "x nearest surface" : "x through depth";
    this.nearBtn.textContent = this.renderer.showNeighbours ? "n neighbours on" : "n neighbours off";
    this.thetaRow.classList.toggle("hidden", this.mode !== "confidence");
    this.canvas.style.cursor = this.tool === "orbit" ? "grab" : "crosshair";
    this.selInfo.textContent = this.selCount ? `${this.selCount.toLocaleString()} points selected` : "no selection (b box · l lasso · p brush)";
    this.wrap.setAttribute("data-selected", String(this.selCount));
    this.wrap.setAttribute("data-mode", this.mode);
    const edits = this.edits?.undoStack.length ?? 0;
    this.actions.querySelector("#submit").disabled = !edits || this.readOnly;
    this.actions.querySelector("#undo").disabled = !edits;
    this.actions.querySelector("#redo").disabled = !(this.edits?.redoStack.length);
    for (const id of ["#accept", "#reject"]) this.actions.querySelector(id).disabled = this.readOnly;
    this.wrap.setAttribute("data-edits", String(edits));
  }

  _renderLegend(counts) {
    const { legend } = this.ctx;
    this.legend.replaceChildren(...legend.classes.map((c) =>
      el("button", { class: "class", "data-raw": String(c.raw_id), title: `assign ${c.name} to the selection`,
        onclick: () => this.assign(c.raw_id) },
      el("span", { class: "swatch", style: `background:${cssRgb(c.raw_id === 0 ? GREY : c.color)}` }),
      el("span", { class: "name" }, c.name), el("span", { class: "count" }, counts.get(c.raw_id)?.toLocaleString() ?? ""))));
    let key = null;
    if (this.mode === "confidence") {
      const stops = [0, 0.25, 0.5, 0.75, 1].map((v) => `${cssRgb(confidenceColor(v))} ${v * 100}%`).join(",");
      key = el("div", { class: "colorbar" }, el("div", { class: "bar", style: `background:linear-gradient(90deg,${stops})` }),
        el("div", { class: "ends" }, el("span", {}, "c = 0"), el("span", {}, "1")));
    } else if (this.mode === "votes") {
      key = el("div", { class: "votes-key" }, ...Array.from({ length: this.T }, (_, k) =>
        el("span", {}, el("span", { class: "swatch", style: `background:${cssRgb(votesColor(k + 1, this.T))}` }), ` ${k + 1}/${this.T} `)),
        el("span", { class: "hint" }, " teachers agreeing with the label"));
    } else if (this.mode === "human") {
      key = el("div", { class: "hint" }, "colours: the frame's human label (same classes as below)");
    }
    this.modeKey.replaceChildren(...(key ? [key] : []));
  }

  // ---------------------------------------------------------------- colours
  /** Colour every point for the mode, the selection on top; ``labelsChanged``: the working
   *  labels changed too (recount the legend). */
  recolour(labelsChanged = false) {
    const n = this.n, rgba = this.rgba, { lut } = this.ctx;
    const a = this.arrays;
    if (this.mode === "class" || this.mode === "human") {
      const lab = this.mode === "class" ? this.edits.labels : a.human;
      for (let i = 0; i < n; i++) {
        const k = (lab[i] & 0xffff) * 3;
        rgba[4 * i] = lut[k]; rgba[4 * i + 1] = lut[k + 1]; rgba[4 * i + 2] = lut[k + 2];
      }
    } else if (this.mode === "confidence") {
      const c = a.confidence, th = Number(this.theta.value);
      for (let i = 0; i < n; i++) {
        if (c[i] < th) { rgba[4 * i] = GREY[0]; rgba[4 * i + 1] = GREY[1]; rgba[4 * i + 2] = GREY[2]; continue; }
        const k = Math.min(255, Math.max(0, Math.round(c[i] * 255))) * 3;
        rgba[4 * i] = confidenceLut[k]; rgba[4 * i + 1] = confidenceLut[k + 1]; rgba[4 * i + 2] = confidenceLut[k + 2];
      }
    } else if (this.mode === "votes") {
      const v = a.votes, pal = [];
      for (let t = 0; t <= this.T; t++) pal.push(votesColor(Math.max(1, t), this.T));
      for (let i = 0; i < n; i++) {
        const p = pal[Math.min(this.T, v[i])];
        rgba[4 * i] = p[0]; rgba[4 * i + 1] = p[1]; rgba[4 * i + 2] = p[2];
      }
    }
    const sel = this.sel;
    for (let i = 0; i < n; i++) {
      rgba[4 * i + 3] = 255;
      if (sel[i]) { rgba[4 * i] = SELECTED[0]; rgba[4 * i + 1] = SELECTED[1]; rgba[4 * i + 2] = SELECTED[2]; }
    }
    this.renderer.setColours(rgba);
    if (labelsChanged || !this._counts) {
      const counts = new Map();
      const lab = this.edits.labels;
      for (let i = 0; i < n; i++) { const s = lab[i] & 0xffff; counts.set(s, (counts.get(s) || 0) + 1); }
      this._counts = counts;
    }
    if (labelsChanged || this._legendMode !== this.mode) this._renderLegend(this._counts);
    this._legendMode = this.mode;
    this._renderTools();
  }

  setMode(m) {
    if (m === "human" && !this.arrays?.human) { this.ctx.toast("this frame has no human label"); return; }
    this.mode = m;
    this.recolour();
  }
  cycleMode() {
    const avail = MODES.filter((m) => m !== "human" || this.arrays?.human);
    this.setMode(avail[(avail.indexOf(this.mode) + 1) % avail.length]);
  }
  setTool(t) { this.tool = t; this._clearOverlay(); this._renderTools(); }
  toggleDepth() { this.surfaceOnly = !this.surfaceOnly; this._renderTools(); }
  toggleNeighbours() { this.renderer.showNeighbours = !this.renderer.showNeighbours; this.renderer.requestRender(); this._renderTools(); }

  // ---------------------------------------------------------------- selection and edits
  /** op: "replace" | "add" | "subtract"; idx: Uint32Array of point indices. */
  applySelection(idx, op) {
    if (op === "replace") this.sel.fill(0);
    const v = op === "subtract" ? 0 : 1;
    for (let k = 0; k < idx.length; k++) this.sel[idx[k]] = v;
    let c = 0;
    for (let i = 0; i < this.n; i++) c += this.sel[i];
    this.selCount = c;
    this.recolour();
  }
  clearSelection() { this.sel.fill(0); this.selCount = 0; this.recolour(); }
  selectedIndices() {
    const out = new Uint32Array(this.selCount);
    for (let i = 0, k = 0; i < this.n; i++) if (this.sel[i]) out[k++] = i;
    return out;
  }
  assign(raw) {
    if (!this.selCount) { this.ctx.toast("select points first (b box · l lasso · p brush)"); return; }
    const changed = this.edits.assign(this.selectedIndices(), raw);
    const name = this.ctx.names.get(raw) ?? raw;
    this.ctx.toast(`${changed.toLocaleString()} points → ${name}`);
    this.sel.fill(0); this.selCount = 0;
    this.acceptArmed = false;
    this.recolour(true);
  }
  undo() { if (this.edits.undo()) this.recolour(true); }
  redo() { if (this.edits.redo()) this.recolour(true); }

  // ---------------------------------------------------------------- decisions
  async decide(kind) {
    if (this.decided) return;
    if (this.readOnly) { this.ctx.toast("this frame is read-only for you: no lease"); return; }
    if (kind === "correct" && !this.edits.dirty) { this.ctx.toast("no edits to submit: press a to accept as is"); return; }
    if (kind === "accept" && this.edits.dirty && !this.acceptArmed) {
      this.acceptArmed = true;
      this.showBanner("You have unsubmitted edits. Press s to submit them as a correction, or a again to accept the pseudo-label as it was.", "warn");
      return;
    }
    const path = `/review-items/${this.item.id}/${kind}`;
    let body;
    if (kind === "correct") {
      body = new FormData();
      body.append("file", this.edits.labelFile(), `${this.item.frame_name}.label`);
    }
    this.status.textContent = `${kind}…`;
    try {
      await api(path, { method: "POST", body });
    } catch (e) {
      this.showBanner(`${kind} failed: ${e.message}`);
      this.status.textContent = "";
      return;
    }
    this.decided = true;
    clearInterval(this.timer);
    this.leased = false;
    const verb = { accept: "accepted", reject: "rejected", correct: "corrected" }[kind];
    this.ctx.toast(`frame ${this.item.frame_name} ${verb}`);
    this.ctx.onDecided(this.item, kind);
  }

  // ---------------------------------------------------------------- keyboard
  onKey(e) {
    const k = e.key;
    if ((e.ctrlKey || e.metaKey) && (k === "z" || k === "Z")) { e.shiftKey ? this.redo() : this.undo(); return true; }
    if ((e.ctrlKey || e.metaKey) && k === "y") { this.redo(); return true; }
    if (e.ctrlKey || e.metaKey || e.altKey) return false;
    const cam = this.renderer.camera;
    const acts = {
      j: () => this.ctx.onNext(), "]": () => this.ctx.onNext(), k: () => this.ctx.onPrev(), "[": () => this.ctx.onPrev(),
      a: () => this.decide("accept"), r: () => this.decide("reject"), s: () => this.decide("correct"),
      c: () => this.cycleMode(), 1: () => this.setMode("class"), 2: () => this.setMode("confidence"),
      3: () => this.setMode("votes"), 4: () => this.setMode("human"),
      t: () => { cam.topDown(); this.renderer.viewChanged(); }, v: () => { cam.reset(); this.renderer.viewChanged(); },
      o: () => this.setTool("orbit"), b: () => this.setTool("box"), l: () => this.setTool("lasso"), p: () => this.setTool("brush"),
      x: () => this.toggleDepth(), n: () => this.toggleNeighbours(), q: () => this.ctx.onQueue(),
      Escape: () => { this.clearSelection(); this.setTool("orbit"); this.acceptArmed = false; },
      "-": () => this._nudgeTheta(-0.05), "=": () => this._nudgeTheta(0.05), "+": () => this._nudgeTheta(0.05),
    };
    const f = acts[k];
    if (!f) return false;
    f();
    return true;
  }
  _nudgeTheta(d) {
    this.theta.value = String(Math.max(0, Math.min(1, Number(this.theta.value) + d)));
    this.thetaLabel.textContent = fmt(this.theta.value, 2);
    if (this.mode !== "confidence") this.mode = "confidence";
    this.recolour();
  }

  // ---------------------------------------------------------------- mouse
  _pos(e) { const r = this.canvas.getBoundingClientRect(); return [e.clientX - r.left, e.clientY - r.top]; }
  _op(e) { return e.altKey ? "subtract" : e.shiftKey ? "add" : "replace"; }

  _bindMouse() {
    const c = this.canvas;
    let drag = null;
    c.addEventListener("contextmenu", (e) => e.preventDefault());
    c.addEventListener("pointerdown", (e) => {
      c.setPointerCapture(e.pointerId);
      c.focus();
      const p = this._pos(e);
      this.tooltip.classList.add("hidden");
      const camera = e.button !== 0 || this.tool === "orbit";
      if (camera) {
        drag = { kind: e.button === 1 || e.shiftKey ? "pan" : "orbit", last: p };
      } else if (this.tool === "box") {
        drag = { kind: "box", start: p, end: p, op: this._op(e) };
      } else if (this.tool === "lasso") {
        drag = { kind: "lasso", poly: [p], op: this._op(e) };
      } else if (this.tool === "brush") {
        const op = e.altKey ? "subtract" : "add";
        drag = { kind: "brush", op };
        this._brushAt(p, op);
      }
    });
    c.addEventListener("pointermove", (e) => {
      const p = this._pos(e);
      if (!drag) { this._hoverSoon(p); if (this.tool === "brush") this._drawBrush(p); return; }
      if (drag.kind === "orbit" || drag.kind === "pan") {
        const dx = p[0] - drag.last[0], dy = p[1] - drag.last[1];
        drag.last = p;
        if (drag.kind === "orbit") this.renderer.camera.orbit(dx, dy);
        else this.renderer.camera.pan(dx, dy, c.clientHeight);
        this.renderer.viewChanged(true);
      } else if (drag.kind === "box") {
        drag.end = p; this._drawBox(drag.start, p);
      } else if (drag.kind === "lasso") {
        drag.poly.push(p); this._drawLasso(drag.poly);
      } else if (drag.kind === "brush") {
        this._drawBrush(p); this._brushAt(p, drag.op);
      }
    });
    const end = (e) => {
      if (!drag) return;
      const proj = () => this.renderer.project();
      if (drag.kind === "box") this.applySelection(selectBox(proj(), drag.start, drag.end, this.surfaceOnly), drag.op);
      else if (drag.kind === "lasso") this.applySelection(selectLasso(proj(), drag.poly, this.surfaceOnly), drag.op);
      if (drag.kind !== "brush") this._clearOverlay();
      drag = null;
    };
    c.addEventListener("pointerup", end);
    c.addEventListener("pointercancel", end);
    c.addEventListener("pointerleave", () => this.tooltip.classList.add("hidden"));
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.renderer.camera.zoom(Math.exp(e.deltaY * 0.001));
      this.renderer.viewChanged(true);
    }, { passive: false });
  }

  _brushAt(p, op) {
    const idx = selectBrush(this.renderer.project(), p, this.brushRadius, this.surfaceOnly);
    if (idx.length) this.applySelection(idx, op);
  }

  _hoverSoon(p) {
    this._hoverAt = p;
    if (this._hoverPending) return;
    this._hoverPending = true;
    requestAnimationFrame(() => { this._hoverPending = false; this._hover(this._hoverAt); });
  }

  _hover(p) {
    if (!this.arrays) return;
    const i = pointAt(this.renderer.project(), p[0], p[1]);
    if (i < 0) { this.tooltip.classList.add("hidden"); return; }
    const a = this.arrays, xyz = a.xyz, names = this.ctx.names;
    const name = (raw) => names.get(raw & 0xffff) ?? `id ${raw & 0xffff}`;
    const lines = [`class: ${name(this.edits.labels[i])}`];
    if (this.edits.labels[i] !== a.label[i]) lines.push(`pseudo-label: ${name(a.label[i])}`);
    if (a.confidence) lines.push(`c: ${a.confidence[i].toFixed(3)}`);
    if (a.votes) lines.push(`votes: ${a.votes[i]} of ${this.T}`);
    if (a.human) lines.push(`human: ${name(a.human[i])}`);
    lines.push(`range: ${Math.hypot(xyz[3 * i], xyz[3 * i + 1], xyz[3 * i + 2]).toFixed(1)} m`);
    lines.push(`point #${i}`);
    this.tooltip.textContent = lines.join("\n");
    this.tooltip.style.left = `${p[0] + 14}px`;
    this.tooltip.style.top = `${p[1] + 14}px`;
    this.tooltip.classList.remove("hidden");
    this.tooltip.dataset.point = String(i);
  }

  _clearOverlay() { this.overlay.replaceChildren(); }
  _drawBox(a, b) {
    this.overlay.replaceChildren(svgEl("rect", { x: Math.min(a[0], b[0]), y: Math.min(a[1], b[1]),
      width: Math.abs(a[0] - b[0]), height: Math.abs(a[1] - b[1]), class: "sel-shape" }));
  }
  _drawLasso(poly) {
    this.overlay.replaceChildren(svgEl("polygon", { points: poly.map((p) => p.join(",")).join(" "), class: "sel-shape" }));
  }
  _drawBrush(p) {
    this.overlay.replaceChildren(svgEl("circle", { cx: p[0], cy: p[1], r: this.brushRadius, class: "sel-shape" }));
  }

  // ---------------------------------------------------------------- benchmark hook
  /** Orbit a full turn in ``frames`` steps, one per animation frame, as a mouse drag does
   *  (``lod``: as the page draws while moving; else every point at full resolution, each
   *  draw forced to finish), timing each draw and the intervals between animation frames. */
  benchOrbit(frames = 120, lod = true) {
    const r = this.renderer;
    return new Promise((resolve) => {
      const draws = [], intervals = [], fractions = [];
      let last = performance.now(), k = 0;
      const step = () => {
        const now = performance.now();
        if (k > 0) intervals.push(now - last);
        last = now;
        r.camera.orbit((2 * Math.PI / frames) / 0.008, 0);
        r.version++;
        r.moving = lod;
        draws.push(r.draw(!lod));
        fractions.push(r.lastFraction);
        if (++k < frames) requestAnimationFrame(step);
        else { r.moving = false; r.requestRender(); resolve({ draws, intervals, fractions }); }
      };
      requestAnimationFrame(step);
    });
  }
}
