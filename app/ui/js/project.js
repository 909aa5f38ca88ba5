// The project page: jobs with progress and ETA, model metrics over time, labeled-set growth,
// the retraining policy. Refreshes every few seconds while shown.

import { api } from "./api.js";
import { el, svgEl } from "./dom.js";

export function eta(seconds) {
  if (seconds === null || seconds === undefined) return "–";
  const s = Math.max(0, Math.round(seconds));
  return s < 90 ? `${s} s` : s < 5400 ? `${Math.round(s / 60)} min` : `${(s / 3600).toFixed(1)} h`;
}
const when = (iso) => (iso ? new Date(iso).toLocaleString() : "–");

/** A small SVG line chart. series: [{name, cls, points: [[t_ms, y], ...], step}]. */
export function lineChart(series, { yLabel, yMin = null, yMax = null, width = 520, height = 220 } = {}) {
  const pad = { l: 48, r: 12, t: 24, b: 34 };
  const all = series.flatMap((s) => s.points);
  const svg = svgEl("svg", { viewBox: `0 0 ${width} ${height}`, class: "chart", role: "img", "aria-label": yLabel });
  if (!all.length) {
    const t = svgEl("text", { x: width / 2, y: height / 2, "text-anchor": "middle", class: "empty" });
    t.textContent = "no data yet";
    svg.append(t);
    return svg;
  }
  let x0 = Math.min(...all.map((p) => p[0])), x1 = Math.max(...all.map((p) => p[0]));
  if (x1 === x0) { x0 -= 30e3; x1 += 30e3; }
  let y0 = yMin ?? Math.min(...all.map((p) => p[1])), y1 = yMax ?? Math.max(...all.map((p) => p[1]));
  if (y1 === y0) { y0 -= 1; y1 += 1; }
  const X = (x) => pad.l + ((x - x0) / (x1 - x0)) * (width - pad.l - pad.r);
  const Y = (y) => height - pad.b - ((y - y0) / (y1 - y0)) * (height - pad.t - pad.b);
  svg.append(svgEl("line", { x1: pad.l, y1: height - pad.b, x2: width - pad.r, y2: height - pad.b, class: "axis" }),
    svgEl("line", { x1: pad.l, y1: pad.t, x2: pad.l, y2: height - pad.b, class: "axis" }));
  for (const v of [y0, (y0 + y1) / 2, y1]) {
    const t = svgEl("text", { x: pad.l - 6, y: Y(v) + 4, "text-anchor": "end", class: "tick" });
    const span = Math.abs(y1 - y0);
    t.textContent = span < 0.05 ? v.toFixed(4) : span < 5 ? v.toFixed(2) : Math.round(v);
    svg.append(t);
  }
  for (const v of [x0, x1]) {
    const t = svgEl("text", { x: X(v), y: height - pad.b + 16, "text-anchor": v === x0 ? "start" : "end", class: "tick" });
    t.textContent = new Date(v).toLocaleTimeString();
    svg.append(t);
  }
  const yl = svgEl("text", { x: 4, y: 12, class: "tick" });
  yl.textContent = yLabel;
  svg.append(yl);
  series.forEach((s, si) => {
    const pts = [...s.points].sort((a, b) => a[0] - b[0]);
    let d = "";
    pts.forEach((p, i) => {
      if (i && s.step) d += ` H${X(p[0])}`;
      d += `${i ? " L" : "M"}${X(p[0])},${Y(p[1])}`;
    });
    svg.append(svgEl("path", { d, class: `series s${si}` }));
    for (const p of pts) svg.append(svgEl("circle", { cx: X(p[0]), cy: Y(p[1]), r: p[2] ? 5 : 3, class: `dot s${si}${p[2] ? " promoted" : ""}` }));
    const lg = svgEl("text", { x: width - pad.r - 4, y: pad.t + 12 + 14 * si, "text-anchor": "end", class: `legend-text s${si}` });
    lg.textContent = s.name;
    svg.append(lg);
  });
  return svg;
}

export class ProjectView {
  constructor(root, projectId) {
    this.root = root;
    this.pid = projectId;
    this.timer = null;
  }
  async open() {
    await this.refresh();
    this.timer = setInterval(() => this.refresh().catch(() => {}), 3000);
  }
  close() { clearInterval(this.timer); }

  async refresh() {
    const [summary, jobs] = await Promise.all([
      api(`/projects/${this.pid}/summary`),
      api(`/projects/${this.pid}/jobs?limit=25`),
    ]);
    this.root.replaceChildren(el("div", { class: "project-page", id: "project-page" },
      el("h2", {}, `Project ${summary.project.name}`),
      el("div", { class: "grid" },
        el("section", { class: "panel" }, el("h3", {}, "Review queue"), this._queue(summary.queue)),
        el("section", { class: "panel", id: "policy" }, el("h3", {}, "Retraining policy"), this._policy(summary.policy)),
        el("section", { class: "panel wide", id: "jobs" }, el("h3", {}, "Jobs"), this._jobs(jobs.items)),
        el("section", { class: "panel", id: "metrics" }, el("h3", {}, "Validation mIoU of model versions"), this._metrics(summary.models)),
        el("section", { class: "panel", id: "growth" }, el("h3", {}, "Labeled set D^l (frames)"), this._growth(summary.labeled)))));
    this.root.querySelector("#project-page").setAttribute("data-loaded", "1");
  }

  _queue(q) {
    return el("p", {}, `${q.open} waiting · ${q.claimed} being reviewed · ${q.decided} decided`);
  }

  _policy(p) {
    const lines = [];
    if (p.active_retrain_job) {
      const j = p.active_retrain_job, pr = j.progress || {};
      lines.push(`retraining now: job #${j.id} (${j.status}${pr.stage ? `, ${pr.stage}` : ""})`);
    }
    if (p.retrain_after_n_accepted) {
      lines.push(`${p.left_until_retrain} more accepted or corrected frames until the next retraining ` +
        `(${p.reviewed_since_last_retrain} of ${p.retrain_after_n_accepted} since the last one)`);
    } else lines.push("no count trigger (retrain_after_n_accepted is not set)");
    if (p.retrain_cron) lines.push(p.cron_error ? `cron ${p.retrain_cron}: ${p.cron_error}`
      : `scheduled by cron "${p.retrain_cron}": next at ${when(p.next_cron_run)}`);
    else lines.push("no schedule (retrain_cron is not set)");
    lines.push(`last retraining started: ${when(p.last_retrain_at)}`);
    return el("ul", {}, ...lines.map((l) => el("li", {}, l)));
  }

  _jobs(jobs) {
    if (!jobs.length) return el("p", { class: "hint" }, "no jobs yet");
    const rows = jobs.map((j) => {
      const pr = j.progress, pct = pr.total ? Math.min(100, (100 * pr.done) / pr.total) : j.status === "succeeded" ? 100 : 0;
      const bar = el("div", { class: `progress ${j.status}` }, el("div", { class: "fill", style: `width:${pct.toFixed(1)}%` }));
      const left = j.status === "running" ? eta(pr.eta_s) : "";
      return el("tr", { "data-job": String(j.id), "data-status": j.status },
        el("td", {}, `#${j.id}`), el("td", {}, j.type), el("td", {}, j.status),
        el("td", {}, bar, el("span", { class: "hint" }, `${pr.stage} ${pr.done}/${pr.total}`)),
        el("td", {}, left), el("td", {}, when(j.created_at)), el("td", { class: "err" }, j.error || ""));
    });
    return el("table", { class: "jobs" },
      el("tr", {}, ...["job", "type", "status", "progress", "ETA", "created", ""].map((h) => el("th", {}, h))), ...rows);
  }

  _metrics(models) {
    const series = ["teacher", "student"].map((role) => ({
      name: role === "teacher" ? "teachers" : "students",
      points: models.filter((m) => m.role === role && m.val_miou !== null && m.val_miou !== undefined)
        .map((m) => [Date.parse(m.created_at), m.val_miou, m.promoted]),
    }));
    return el("div", {}, lineChart(series, { yLabel: "val mIoU", yMin: 0 }),
      el("p", { class: "hint" }, `${models.length} model versions · big dots: promoted`));
  }

  _growth(g) {
    const pts = g.series.map((s) => [Date.parse(s.at), s.labeled]);
    pts.unshift([pts.length ? pts[0][0] - 1000 : Date.now(), g.initial]);
    return el("div", {}, lineChart([{ name: "labeled frames", points: pts, step: true }], { yLabel: "frames" }),
      el("p", { class: "hint" }, `${g.labeled} labeled now: ${g.initial} from uploads, ${g.series.length} from reviews`));
  }
}
