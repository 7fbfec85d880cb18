// The paampc dashboard: hash-routed pages over the REST API under /api/v1, polled every
// POLL_MS while the tab is visible (job and study reads revalidate by ETag, so an unchanged one
// costs a 304). No build step; the same endpoints and error bodies every other client sees.
"use strict";

const API = "/api/v1";
const POLL_MS = 2000;
const TOKEN_KEY = "paampc-token";
const ACTIVE = new Set(["queued", "running"]);

// The error body of every API error: an RFC 9457 problem {type, title, status, detail, errors},
// errors a list of {field, reason} for invalid input (422), field empty where the body as a whole
// was refused. A proxy's page in front of the service is not one: its status alone is shown.
class ApiError extends Error {
  constructor(status, body) {
    const problem = body && typeof body === "object" ? body : {};
    const fields = (problem.errors || []).map((e) => (e.field ? `${e.field}: ${e.reason}` : e.reason)).join("; ");
    const text = fields || problem.detail || (typeof body === "string" && body.length < 200 ? body : "");
    super(`${status} ${problem.title || ""} ${text}`.replace(/\s+/g, " ").trim());
    this.status = status;
  }
}

async function api(path, options = {}) {
  const headers = { ...(options.headers || {}) };
  const token = sessionStorage.getItem(TOKEN_KEY);
  if (token) headers.Authorization = `Bearer ${token}`;
  if (options.json !== undefined) {
    headers["Content-Type"] = "application/json";
    options = { ...options, body: JSON.stringify(options.json) };
  }
  const res = await fetch(API + path, { ...options, headers });
  const body = (res.headers.get("content-type") || "").includes("json") ? await res.json() : await res.text();
  if (!res.ok) throw new ApiError(res.status, body);
  return body;
}

// Downloads go through fetch so that they carry the bearer token when auth is on.
async function download(path, filename) {
  const token = sessionStorage.getItem(TOKEN_KEY);
  const res = await fetch(API + path, { headers: token ? { Authorization: `Bearer ${token}` } : {} });
  if (!res.ok) throw new ApiError(res.status, await res.json().catch(() => null));
  const url = URL.createObjectURL(await res.blob());
  const a = h("a", { href: url, download: filename });
  document.body.appendChild(a);
  a.click();
  a.remove();
  URL.revokeObjectURL(url);
}

// -- DOM helpers ----------------------------------------------------------------------------

function h(tag, attrs, ...children) {
  const e = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs || {})) {
    if (v === undefined || v === null || v === false) continue;
    if (k.startsWith("on")) e.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(e.dataset, v);
    else e.setAttribute(k, v === true ? "" : v);
  }
  for (const c of children.flat()) if (c !== null && c !== undefined) e.append(c instanceof Node ? c : String(c));
  return e;
}

const num = (v, digits = 3) => (v === null || v === undefined || Number.isNaN(v) ? "–" : Charts.fmt(+(+v).toPrecision(digits)));
const when = (iso) => (iso ? new Date(iso).toLocaleString() : "–");
const badge = (s) => h("span", { class: `state state-${s}`, dataset: { state: s } }, s);
const link = (href, text) => h("a", { href }, text);
const card = (label, value) => h("div", { class: "card" }, h("b", {}, value), h("small", {}, label));

function duration(s) {
  if (s === null || s === undefined) return "–";
  if (s < 90) return `${Math.round(s)} s`;
  if (s < 5400) return `${Math.round(s / 60)} min`;
  return `${(s / 3600).toFixed(1)} h`;
}

function table(headers, rows, attrs = {}) {
  return h("table", attrs, h("thead", {}, h("tr", {}, headers.map((c) => h("th", {}, c)))),
    h("tbody", {}, rows.length ? rows : [h("tr", {}, h("td", { colspan: headers.length, class: "muted" }, "none yet"))]));
}

function progressBar(p) {
  const total = Math.max(1, p.samples_total);
  const pct = (n) => `${(100 * n) / total}%`;
  const running = Math.max(0, p.samples_done - p.accepted - p.failed);
  return h("div", { class: "bar", title: `${p.accepted} accepted, ${p.failed} failed of ${p.samples_total}`, dataset: { done: p.samples_done, total: p.samples_total } },
    h("span", { class: "ok", style: `left:0;width:${pct(p.accepted)}` }),
    h("span", { class: "bad", style: `left:${pct(p.accepted)};width:${pct(p.failed)}` }),
    h("span", { class: "run", style: `left:${pct(p.accepted + p.failed)};width:${pct(running)}` }));
}

// -- pages: each returns {controls?: () => Node, view: async () => Node} ---------------------

const pages = {};

pages.jobs = () => ({
  controls: async () => {
    const systems = await api("/systems");
    const form = h("form", { class: "inline", id: "job-form" },
      h("label", {}, "system", h("select", { name: "system" }, systems.map((s) => h("option", { value: s.system }, s.system)))),
      h("label", {}, "samples", h("input", { name: "samples", type: "number", min: 1, value: 200, required: true })),
      h("label", {}, "shard size", h("input", { name: "shard_size", type: "number", min: 1, value: 50, required: true })),
      h("label", {}, "seed", h("input", { name: "seed", type: "number", min: 0, value: 0 })),
      h("label", {}, "priority", h("input", { name: "priority", type: "number", value: 0 })),
      h("button", { type: "submit" }, "Submit synthesis job"));
    form.addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = new FormData(form);
      const job = await act(() => api("/jobs", { method: "POST", json: {
        system: f.get("system"), samples: +f.get("samples"), shard_size: +f.get("shard_size"), seed: +f.get("seed"), priority: +f.get("priority"),
      } }));
      if (job) location.hash = `#/jobs/${job.id}`;
    });
    return h("div", {}, h("h2", {}, "Synthesis jobs"), form);
  },
  view: async () => {
    const page = await api("/jobs?limit=100");
    return table(["job", "system", "state", "progress", "accepted", "failed", "shards", "rate", "ETA", "created"],
      page.items.map((j) => h("tr", { dataset: { job: j.id } },
        h("td", {}, link(`#/jobs/${j.id}`, j.id)), h("td", {}, j.system), h("td", {}, badge(j.state)),
        h("td", {}, progressBar(j.progress)), h("td", { class: "num" }, j.progress.accepted), h("td", { class: "num" }, j.progress.failed),
        h("td", { class: "num" }, `${j.progress.shards_done}/${j.progress.shards_total}`),
        h("td", { class: "num" }, ACTIVE.has(j.state) ? `${num(j.progress.rate)} /s` : "–"),
        h("td", { class: "num" }, ACTIVE.has(j.state) ? duration(j.progress.eta_s) : "–"), h("td", {}, when(j.created_at)))),
      { id: "jobs-table" });
  },
});

// A job's page reads its shards a page at a time (SHARD_PAGE of them); the status counts come
// with the job, summed by the service.
const SHARD_PAGE = 100;

pages.job = (id) => {
  let offset = 0;
  const turn = (to) => () => { offset = to; refresh(); };
  return {
    view: async () => {
      const [j, shards] = await Promise.all([api(`/jobs/${id}`), api(`/jobs/${id}/shards?limit=${SHARD_PAGE}&offset=${offset}`)]);
      const p = j.progress;
      const cancel = h("button", { class: "danger", id: "cancel-job", disabled: !ACTIVE.has(j.state) || j.cancel_requested,
        onclick: () => act(() => api(`/jobs/${id}/cancel`, { method: "POST" })) }, j.cancel_requested ? "Cancelling…" : "Cancel job");
      const last = shards.offset + shards.items.length;
      return h("div", {},
        h("h2", {}, `Job ${j.id} `, badge(j.state), " ", cancel),
        h("div", { class: "cards" }, card("accepted", p.accepted), card("failed", p.failed), card("samples done", `${p.samples_done}/${p.samples_total}`),
          card("shards done", `${p.shards_done}/${p.shards_total}`), card("rate", `${num(p.rate)} /s`), card("ETA", ACTIVE.has(j.state) ? duration(p.eta_s) : "–")),
        progressBar(p),
        j.error ? h("p", { class: "err" }, j.error) : null,
        h("p", {}, `${j.system}, seed ${j.seed}, shard size ${j.shard_size}, sampling ${j.sampling}, priority ${j.priority} · `,
          link(`#/datasets/${j.dataset_id}`, "dataset")),
        h("h3", {}, "Sample status"),
        table(["status", "samples", "share"], Object.entries(p.status_counts || {}).map(([k, v]) =>
          h("tr", {}, h("td", {}, k), h("td", { class: "num" }, v), h("td", { class: "num" }, `${num((100 * v) / Math.max(1, p.samples_done))} %`))),
        { id: "status-table" }),
        h("h3", {}, "Shards"),
        h("p", { class: "pager", id: "shards-pager" },
          h("button", { id: "shards-prev", disabled: shards.offset === 0, onclick: turn(Math.max(0, offset - SHARD_PAGE)) }, "‹ previous"),
          ` ${shards.total ? shards.offset + 1 : 0}–${last} of ${shards.total} `,
          h("button", { id: "shards-next", disabled: last >= shards.total, onclick: turn(offset + SHARD_PAGE) }, "next ›")),
        table(["shard", "state", "attempts", "samples", "accepted", "node", "last error"], shards.items.map((s) =>
          h("tr", {}, h("td", { class: "num" }, s.index), h("td", {}, badge(s.state)), h("td", { class: "num" }, s.attempts),
            h("td", { class: "num" }, s.n_samples), h("td", { class: "num" }, s.accepted), h("td", { class: "mono" }, (s.node_id || "–").slice(0, 12)),
            h("td", { class: "err" }, s.last_error || ""))), { id: "shards-table" }));
    },
  };
};

pages.datasets = () => ({
  view: async () => {
    const page = await api("/jobs?limit=100");
    return h("div", {}, h("h2", {}, "Datasets"), h("p", { class: "muted" }, "Every synthesis job writes one dataset of the same id."),
      table(["dataset", "system", "job state", "rows written", "accepted", "created"], page.items.map((j) =>
        h("tr", {}, h("td", {}, link(`#/datasets/${j.id}`, j.id)), h("td", {}, j.system), h("td", {}, badge(j.state)),
          h("td", { class: "num" }, j.progress.samples_done), h("td", { class: "num" }, j.progress.accepted), h("td", {}, when(j.created_at))))));
  },
});

pages.dataset = (id) => ({
  view: async () => {
    const [d, hist] = await Promise.all([api(`/datasets/${id}`), api(`/datasets/${id}/histograms?bins=24`)]);
    return h("div", {},
      h("h2", {}, `Dataset ${id} `, badge(d.job_state)),
      h("div", { class: "cards" }, card("rows", d.rows), card("accepted (ok)", hist.accepted), card("shards", d.shards.length),
        ...Object.entries(d.status_counts).map(([k, v]) => card(k, v))),
      h("h3", {}, "Sampled states"), h("div", { class: "charts", id: "state-histograms" }, hist.states.map(Charts.histogram)),
      h("h3", {}, "Solves (accepted samples)"), h("div", { class: "charts", id: "solve-histograms" }, hist.solve.map(Charts.histogram)),
      h("h3", {}, "Schema"), table(["column", "type"], d.arrow_schema.map((f) => h("tr", {}, h("td", { class: "mono" }, f.name), h("td", { class: "mono" }, f.type)))),
      h("h3", {}, "Shards"), table(["shard", "rows", "size", "file"], d.shards.map((s) => h("tr", {}, h("td", { class: "num" }, s.index),
        h("td", { class: "num" }, s.rows), h("td", { class: "num" }, `${num(s.size_bytes / 1024)} kB`),
        h("td", {}, h("a", { href: "#", onclick: (ev) => { ev.preventDefault(); act(() => download(s.download.slice(API.length), s.file)); } }, s.file))))));
  },
});

pages.models = () => ({
  controls: async () => {
    const form = h("form", { class: "inline", id: "training-form" },
      h("label", {}, "dataset id", h("input", { name: "dataset_id", required: true, size: 34 })),
      h("label", {}, "epochs", h("input", { name: "epochs", type: "number", min: 1, value: 400 })),
      h("label", {}, "seed", h("input", { name: "seed", type: "number", min: 0, value: 0 })),
      h("button", { type: "submit" }, "Train"));
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const f = new FormData(form);
      act(() => api("/trainings", { method: "POST", json: { dataset_id: f.get("dataset_id"), epochs: +f.get("epochs"), seed: +f.get("seed") } }));
    });
    return h("div", {}, h("h2", {}, "Trainings and models"), form);
  },
  view: async () => {
    const [trainings, models] = await Promise.all([api("/trainings?limit=100"), api("/models?limit=100")]);
    return h("div", {},
      h("h3", {}, "Trainings"),
      table(["training", "dataset", "state", "progress", "model", "created"], trainings.items.map((t) => h("tr", {},
        h("td", { class: "mono" }, t.id), h("td", {}, link(`#/datasets/${t.dataset_id}`, t.dataset_id)), h("td", {}, badge(t.state)),
        h("td", {}, t.progress ? `${t.progress.network} epoch ${t.progress.epoch}, val ${num(t.progress.val_loss)}` : t.error || "–"),
        h("td", {}, t.model_id ? link(`#/models/${t.model_id}`, t.model_id) : "–"), h("td", {}, when(t.created_at))))),
      h("h3", {}, "Models"),
      table(["model", "system", "dataset", "rel. RMSE Ũ", "train rows", "closed loop", "created"], models.items.map((m) => h("tr", {},
        h("td", {}, link(`#/models/${m.id}`, m.id)), h("td", {}, m.system), h("td", {}, link(`#/datasets/${m.dataset_id}`, m.dataset_id)),
        h("td", { class: "num" }, num(m.metrics.rmse_u_rel)), h("td", { class: "num" }, m.metrics.n_train ?? "–"),
        h("td", {}, m.validation ? "validated" : "–"), h("td", {}, when(m.created_at))))));
  },
});

function validationRows(v) {
  return Object.entries(v).filter(([k]) => k !== "settings").map(([k, x]) => (Array.isArray(x)
    ? h("tr", {}, h("td", {}, k), h("td", { colspan: 4, class: "num" }, `[${x.map((e) => num(e)).join(", ")}]`))
    : x && typeof x === "object"
    ? h("tr", {}, h("td", {}, k), h("td", { class: "num" }, x.episodes ?? "–"), h("td", { class: "num" }, x.success_rate === undefined ? "–" : `${num(100 * x.success_rate)} %`),
      h("td", { class: "num" }, num(x.mean_reward)), h("td", { class: "num" }, num(x.min_reward)))
    : h("tr", {}, h("td", {}, k), h("td", { colspan: 4, class: "num" }, num(x)))));
}

pages.model = (id) => ({
  view: async () => {
    const [m, history] = await Promise.all([api(`/models/${id}`), api(`/models/${id}/history`)]);
    const curves = ["action", "sensitivity"].map((net) => {
      const recs = history.filter((r) => r.network === net);
      return Charts.lines(`${net} network loss`, "epoch", [
        { label: "train", color: "#2563eb", points: recs.map((r) => [r.epoch, r.train_loss]) },
        { label: "validation", color: "#ea580c", points: recs.map((r) => [r.epoch, r.val_loss]) }], { yLog: true });
    });
    const mt = m.metrics;
    return h("div", {},
      h("h2", {}, `Model ${m.id}`), h("p", {}, `${m.system}, trained on `, link(`#/datasets/${m.dataset_id}`, m.dataset_id)),
      h("div", { class: "cards" }, card("rel. RMSE Ũ", num(mt.rmse_u_rel)), card("train rows", mt.n_train ?? "–"), card("val rows", mt.n_val ?? "–"),
        card("train time", duration(mt.train_time_s))),
      h("h3", {}, "Training curves"), h("div", { class: "charts", id: "training-curves" }, curves),
      h("h3", {}, "Sensitivity network: relative RMSE per parameter"),
      table(["θ", "θ_nom", "rel. RMSE G̃"], m.parameter_names.map((n, i) => h("tr", {}, h("td", {}, n), h("td", { class: "num" }, num(m.theta_nominal[i], 4)),
        h("td", { class: "num" }, num((mt.rmse_g_rel || {})[n]))))),
      h("h3", {}, m.validation?.settings?.noise ? "Closed loop, with the robot's noise" : "Closed loop"),
      m.validation ? table(["case", "episodes", "success", "mean reward", "min reward"], validationRows(m.validation), { id: "validation-table" }) : h("p", { class: "muted" }, "not validated"),
      h("h3", {}, "Artifacts"),
      h("p", {}, Object.entries(m.artifacts).flatMap(([fmt, path]) => [h("a", { href: "#", onclick: (ev) => { ev.preventDefault(); act(() => download(path.slice(API.length), `${m.id}-${fmt}`)); } }, fmt), " "])));
  },
});

pages.studies = () => ({
  view: async () => {
    const page = await api("/studies?limit=100");
    return h("div", {}, h("h2", {}, "Tuning studies"),
      table(["study", "system", "strategy", "state", "trials", "told", "crashed", "best reward", "created"], page.items.map((s) => h("tr", {},
        h("td", {}, link(`#/studies/${s.id}`, s.id)), h("td", {}, s.system), h("td", {}, s.strategy), h("td", {}, badge(s.state)),
        h("td", { class: "num" }, s.trials), h("td", { class: "num" }, s.told), h("td", { class: "num" }, s.failed),
        h("td", { class: "num" }, num(s.best_reward)), h("td", {}, when(s.created_at))))));
  },
});

pages.study = (id) => ({
  view: async () => {
    const s = await api(`/studies/${id}`);
    const told = s.trials.filter((t) => t.status === "completed" || t.status === "failed")
      .sort((a, b) => new Date(a.finished_at) - new Date(b.finished_at));
    let best = -Infinity;
    const bestLine = told.map((t, i) => [i + 1, (best = Math.max(best, t.reward))]);
    const ok = told.map((t, i) => [i + 1, t.reward, t.status]);
    const charts = [Charts.lines("reward per episode", "episode", [
      { label: "episode", color: "#2563eb", dots: true, points: ok.filter((p) => p[2] === "completed") },
      { label: "crashed", color: "#dc2626", dots: true, points: ok.filter((p) => p[2] === "failed") },
      { label: "best so far", color: "#111827", step: true, points: bestLine }])];
    const tr = s.trust_region;
    if (tr && tr.history) charts.push(Charts.lines("trust-region length L", "episode", [
      { label: "L", color: "#7c3aed", step: true, points: [[0, s.settings.length_init], ...tr.history.map((L, i) => [i + 1, L])] }]));
    const close = h("button", { class: "danger", id: "close-study", disabled: s.state !== "open", onclick: () => act(() => api(`/studies/${id}/close`, { method: "POST" })) }, "Close study");
    const names = s.parameters.map((p) => p.name);
    return h("div", {},
      h("h2", {}, `Study ${s.id} `, badge(s.state), " ", close),
      h("div", { class: "cards" }, card("system", s.system), card("strategy", s.strategy), card("episodes told", told.length),
        card("best reward", s.best ? num(s.best.reward) : "–"), tr ? card("trust region L", num(tr.length)) : null, tr ? card("restarts", tr.restarts) : null,
        s.crash_budget ? card("crash budget", `${s.crash_budget.crashes} of ${s.crash_budget.max_crashes}${s.crash_budget.spent ? ", spent" : ""}`) : null),
      s.warm_start.length ? h("p", { id: "warm-start" }, `Head start from ${s.source_trials} told trials of `,
        ...s.warm_start.flatMap((w, i) => [i ? ", " : "", link(`#/studies/${w}`, w)]), " (never this study's own trials)") : null,
      h("div", { class: "charts", id: "study-charts" }, charts),
      h("h3", {}, "Best θ against θ_nom"),
      table(["θ", "θ_nom", "best", "Δ", "Δ / range"], s.parameters.map((p) => {
        const nom = s.nominal[p.name], b = s.best ? s.best.theta[p.name] : null;
        return h("tr", {}, h("td", {}, p.name), h("td", { class: "num" }, num(nom, 4)), h("td", { class: "num" }, num(b, 4)),
          h("td", { class: "num" }, b === null ? "–" : num(b - nom)), h("td", { class: "num" }, b === null ? "–" : `${num((100 * (b - nom)) / (p.upper - p.lower))} %`));
      }), { id: "best-theta" }),
      h("h3", {}, "Trials ", h("a", { href: "#", onclick: (ev) => { ev.preventDefault(); act(() => download(`/studies/${id}/trials.csv`, `${id}-trials.csv`)); } }, "(CSV)")),
      table(["trial", "status", "reward", "client", ...names, "reason"], s.trials.slice().reverse().map((t) => h("tr", {},
        h("td", { class: "num" }, t.trial_id), h("td", {}, badge(t.status)), h("td", { class: "num" }, num(t.reward)), h("td", {}, t.client_id),
        ...names.map((n) => h("td", { class: "num" }, num(t.theta[n], 4))), h("td", { class: "err" }, t.failure_reason || "")))));
  },
});

// A campaign's page: per round what it labelled, trained and chose, and the test figures against
// the core-hours spent so far; a study on the best model is one click.
pages.campaigns = () => ({
  controls: async () => {
    const systems = await api("/systems");
    const form = h("form", { class: "inline", id: "campaign-form" },
      h("label", {}, "system", h("select", { name: "system" }, systems.map((s) => h("option", { value: s.system }, s.system)))),
      h("label", {}, "seed", h("input", { name: "seed", type: "number", min: 0, value: 0 })),
      h("label", {}, "rounds", h("input", { name: "max_rounds", type: "number", min: 1, value: 6 })),
      h("label", {}, "core-hours", h("input", { name: "core_hours", type: "number", min: 0.01, step: "any", value: 5 })),
      h("button", { type: "submit" }, "Start campaign"));
    form.addEventListener("submit", async (ev) => {
      ev.preventDefault();
      const f = new FormData(form);
      const c = await act(() => api("/campaigns", { method: "POST", json: {
        system: f.get("system"), seed: +f.get("seed"), budget: { max_rounds: +f.get("max_rounds"), core_hours: +f.get("core_hours") },
      } }));
      if (c) location.hash = `#/campaigns/${c.id}`;
    });
    return h("div", {}, h("h2", {}, "Campaigns"), form);
  },
  view: async () => {
    const page = await api("/campaigns?limit=100");
    return table(["campaign", "system", "state", "round", "step", "best model", "core-h", "created"], page.items.map((c) => h("tr", { dataset: { campaign: c.id } },
      h("td", {}, link(`#/campaigns/${c.id}`, c.id)), h("td", {}, c.system), h("td", {}, badge(c.state)), h("td", { class: "num" }, c.round),
      h("td", {}, ACTIVE.has(c.state) ? c.step : "–"), h("td", {}, c.best_model_id ? link(`#/models/${c.best_model_id}`, c.best_model_id) : "–"),
      h("td", { class: "num" }, num(c.core_hours)), h("td", {}, when(c.created_at)))), { id: "campaigns-table" });
  },
});

pages.campaign = (id) => ({
  view: async () => {
    const c = await api(`/campaigns/${id}`);
    const tested = c.rounds.filter((r) => r.test);
    const at = (key) => tested.map((r) => [r.core_hours, r.test[key]]);
    const charts = tested.length ? [Charts.lines("test instances against core-hours", "core-hours", [
      { label: "crash-free told θ_nom", color: "#16a34a", dots: true, points: at("crash_free") },
      { label: "success told the true θ", color: "#2563eb", dots: true, points: at("success_true") }]),
    Charts.lines("mean reward against core-hours", "core-hours", [
      { label: "told θ_nom", color: "#9333ea", dots: true, points: at("mean_reward_nominal") },
      { label: "told the true θ", color: "#2563eb", dots: true, points: at("mean_reward_true") },
      { label: "nominal plant", color: "#ea580c", dots: true, points: at("nominal_plant_reward") },
      { label: "the expert in the robot's structure", color: "#6b7280", points: at("expert_nominal_reward") },
      { label: "the MPC as it is", color: "#111827", points: at("mpc_nominal_reward") }])] : [];
    const cancel = h("button", { class: "danger", id: "cancel-campaign", disabled: !ACTIVE.has(c.state), onclick: () => act(() => api(`/campaigns/${id}/cancel`, { method: "POST" })) }, "Cancel");
    const study = h("button", { id: "study-on-best", disabled: !c.best_model_id, onclick: async () => {
      const s = await act(() => api("/studies", { method: "POST", json: { system: c.system, model_id: c.best_model_id } }));
      if (s) location.hash = `#/studies/${s.id}`;
    } }, "Open a study on the best model");
    return h("div", {},
      h("h2", {}, `Campaign ${c.id} `, badge(c.state), " ", cancel, " ", study),
      h("div", { class: "cards" }, card("system", c.system), card("round", c.round), card("step", ACTIVE.has(c.state) ? c.step : "–"),
        card("core-hours", `${num(c.core_hours)} of ${num(c.spec.budget.core_hours)}`),
        card("best model", c.best_model_id ? link(`#/models/${c.best_model_id}`, c.best_model_id) : "–"),
        card("ended", c.stop_reason || c.error || "–")),
      h("div", { class: "charts", id: "campaign-charts" }, charts),
      h("h3", {}, "Rounds"),
      table(["round", "labelled", "samples", "jobs", "trainings", "model", "crash-free", "success (true θ)", "gain [95 %]", "nominal plant (expert)", "core-h"],
        c.rounds.map((r) => h("tr", { dataset: { round: r.round } },
          h("td", { class: "num" }, r.round), h("td", {}, r.kind || "–"), h("td", { class: "num", title: r.samples_by_kind ? Object.entries(r.samples_by_kind).map(([k, n]) => `${k} ${n}`).join(", ") : "" }, r.samples_by_kind ? Object.values(r.samples_by_kind).join(" + ") : (r.samples ?? "–")),
          h("td", {}, ...((r.job_ids || []).length ? r.job_ids.flatMap((j, i) => [i ? ", " : "", link(`#/jobs/${j}`, j)]) : ["–"])), h("td", {}, (r.training_ids || []).join(", ") || "–", ...(r.init_model_id ? [" from ", link(`#/models/${r.init_model_id}`, r.init_model_id)] : [])),
          h("td", {}, r.model_id ? link(`#/models/${r.model_id}`, r.model_id) : "–"),
          h("td", { class: "num" }, r.test ? `${num(100 * r.test.crash_free)} %` : "–"),
          h("td", { class: "num" }, r.test ? `${num(100 * r.test.success_true)} %` : "–"),
          h("td", { class: "num" }, r.test ? `${num(r.test.gain)} [${num(r.test.gain_low)}, ${num(r.test.gain_high)}]` : "–"),
          h("td", { class: "num" }, r.test ? `${num(r.test.nominal_plant_reward)} (${num(r.test.expert_nominal_reward)})` : "–"),
          h("td", { class: "num" }, r.core_hours !== undefined ? num(r.core_hours) : "–"))), { id: "rounds-table" }),
      h("h3", {}, "Selection: each round's seeds on the selection instances"),
      h("p", { class: "muted" }, "The round's model is the seed with the highest score: the targets it meets there first, then crash-free share and success, then reward."),
      table(["round", "model", "crash-free", "success (true θ)", "gain [95 %]", "nominal plant (expert)", "score"],
        c.rounds.flatMap((r) => Object.entries(r.selection || {}).map(([m, f]) => h("tr", { dataset: { round: r.round, model: m }, class: m === r.model_id ? "chosen" : "" },
          h("td", { class: "num" }, r.round), h("td", {}, link(`#/models/${m}`, m), m === r.model_id ? " (chosen)" : ""),
          h("td", { class: "num" }, `${num(100 * f.crash_free)} %`), h("td", { class: "num" }, `${num(100 * f.success_true)} %`),
          h("td", { class: "num" }, `${num(f.gain)} [${num(f.gain_low)}, ${num(f.gain_high)}]`),
          h("td", { class: "num" }, f.expert_nominal_reward === undefined ? num(f.nominal_plant_reward) : `${num(f.nominal_plant_reward)} (${num(f.expert_nominal_reward)})`),
          h("td", { class: "num" }, f.score === undefined ? "–" : num(f.score))))), { id: "selection-table" }));
  },
});

// -- router and polling ---------------------------------------------------------------------

let current = { key: null, page: null, timer: null, seq: 0 };

// An error of the user's own action stays until the next action or page; a failed poll's
// error clears itself when a poll succeeds again.
let actionError = false;

function showError(message, fromAction = false) {
  const e = document.getElementById("error");
  e.hidden = !message;
  e.textContent = message || "";
  actionError = Boolean(message) && fromAction;
}

async function act(fn) {
  try {
    const out = await fn();
    showError(null);
    refresh();
    return out;
  } catch (err) {
    handle(err, true);
    return null;
  }
}

function handle(err, fromAction = false) {
  if (err instanceof ApiError && err.status === 401) {
    document.getElementById("auth").hidden = false;
    showError(sessionStorage.getItem(TOKEN_KEY) ? "The token was refused." : null);
  } else {
    showError(err.message, fromAction);
  }
  document.getElementById("live").classList.add("stale");
}

function route() {
  const [name, id] = (location.hash.replace(/^#\/?/, "") || "jobs").split("/");
  const single = { jobs: "job", datasets: "dataset", models: "model", campaigns: "campaign", studies: "study" };
  const key = id ? single[name] : name;
  return pages[key] ? { key: `${key}/${id || ""}`, nav: name, make: () => pages[key](decodeURIComponent(id || "")) } : null;
}

async function refresh() {
  const page = current.page;
  if (!page || document.hidden) return;
  const seq = ++current.seq;
  try {
    const node = await page.view();
    if (seq !== current.seq || page !== current.page) return; // a newer render won
    document.getElementById("view").replaceChildren(node);
    document.getElementById("auth").hidden = true;
    document.getElementById("live").classList.remove("stale");
    if (!actionError) showError(null);
  } catch (err) {
    handle(err);
  }
}

async function navigate() {
  const r = route();
  clearInterval(current.timer);
  document.querySelectorAll("header nav a").forEach((a) => a.classList.toggle("active", r && a.dataset.nav === r.nav));
  document.getElementById("controls").replaceChildren();
  document.getElementById("view").replaceChildren();
  showError(null);
  if (!r) { showError(`no page ${location.hash}`); return; }
  current = { key: r.key, page: r.make(), timer: null, seq: current.seq };
  if (current.page.controls) {
    try { document.getElementById("controls").replaceChildren(await current.page.controls()); } catch (err) { handle(err); }
  }
  await refresh();
  poll();
}

// Polls run only while the tab is visible: a hidden tab stops its timer, and showing it again
// refreshes at once and polls on.
function poll() {
  clearInterval(current.timer);
  current.timer = document.hidden ? null : setInterval(refresh, POLL_MS);
}

document.addEventListener("visibilitychange", () => {
  poll();
  if (!document.hidden) refresh();
});

document.getElementById("token-form").addEventListener("submit", (ev) => {
  ev.preventDefault();
  sessionStorage.setItem(TOKEN_KEY, document.getElementById("token-input").value.trim());
  navigate();
});
window.addEventListener("hashchange", navigate);
navigate();
