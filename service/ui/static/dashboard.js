/* DFSM dashboard: every page is drawn from the /v1 JSON of the API (session cookie auth). */
"use strict";

const UNITS = JSON.parse(document.body.dataset.units || "{}");
const TERMINAL = ["done", "failed", "cancelled"];
const POLL_MS = 2000;

function unitOf(name) {
  return (UNITS.metrics || {})[name] || (UNITS.variables || {})[name] || (UNITS.signals || {})[name] || null;
}
function label(name, unit) {
  const u = unit === undefined ? unitOf(name) : unit;
  return u ? `${name} [${u}]` : name;
}
function fmt(v, digits) {
  if (v === null || v === undefined) return "-";
  if (typeof v === "number") {
    if (!isFinite(v)) return "-";
    const a = Math.abs(v);
    if (a !== 0 && (a >= 1e5 || a < 1e-3)) return Number(v.toPrecision(digits || 5)).toExponential();
    return Number(v.toPrecision(digits || 6)).toString();
  }
  return String(v);
}
function esc(s) {
  return String(s).replace(/[&<>"']/g, c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
}
function el(html) {
  const t = document.createElement("template");
  t.innerHTML = html.trim();
  return t.content.firstElementChild;
}
async function api(path) {
  const r = await fetch(path, {credentials: "same-origin", headers: {"Accept": "application/json"}});
  if (r.status === 401) { location.href = "/ui/login?next=" + encodeURIComponent(location.pathname); throw new Error("401"); }
  const body = await r.json().catch(() => ({}));
  if (!r.ok) { const e = new Error(typeof body.detail === "string" ? body.detail : `${r.status}`); e.status = r.status; throw e; }
  return body;
}
function badge(status) { return `<span class="badge ${esc(status)}">${esc(status)}</span>`; }
function objName(spec) {
  const o = (spec.objectives || [])[0];
  return o ? (typeof o === "string" ? o : o.name) : "objective";
}
const PLOT_CFG = {displaylogo: false, responsive: true, displayModeBar: "hover"};
function plot(id, traces, layout) {
  const div = document.getElementById(id);
  if (!div) return;
  const lay = Object.assign({margin: {l: 70, r: 20, t: 40, b: 48}, legend: {orientation: "h", y: -0.2},
    hovermode: "closest"}, layout);
  if (lay.title && lay.title.text) lay.title = Object.assign({x: 0.01, xanchor: "left", font: {size: 14}}, lay.title);
  Plotly.react(div, traces, lay, PLOT_CFG);
  div.dataset.points = String(traces.reduce((n, t) => n + (t.x ? t.x.length : 0), 0));
  div.dataset.rendered = "1";
}

/* ------------------------------------------------------------------ studies list */
function progressFraction(s) {
  const p = s.progress || {}, opt = s.spec.optimizer || {};
  if (s.status === "done") return 1;
  const maxHf = opt.max_hf || null, maxIt = ((opt.trust_region || {}).max_iter) || null;
  if (maxHf && p.n_hf) return Math.min(1, p.n_hf / maxHf);
  if (maxIt && p.iteration) return Math.min(1, p.iteration / maxIt);
  return null;
}
async function pageStudies() {
  const main = document.getElementById("main");
  main.innerHTML = `<h1>Studies</h1><section class="card"><table id="studies"><thead><tr>
    <th class="num">id</th><th>name</th><th>kind / fidelity</th><th>status</th><th>phase</th><th>progress</th>
    <th class="num">iteration</th><th class="num">HF</th><th class="num">LF</th><th class="num">best objective</th>
    <th>updated</th></tr></thead><tbody></tbody></table><p class="muted" id="studies-count"></p></section>`;
  async function refresh() {
    const body = await api("/v1/studies?limit=200");
    const tb = main.querySelector("#studies tbody");
    tb.innerHTML = "";
    for (const s of body.data) {
      const p = s.progress || {}, best = (p.best || {}).objective, f = progressFraction(s), on = objName(s.spec);
      const tr = el(`<tr class="clickable" data-id="${s.id}"><td class="num">${s.id}</td>
        <td><a href="/ui/studies/${s.id}">${esc(s.name)}</a></td><td>${esc(s.kind)} / ${esc(s.fidelity)}</td>
        <td>${badge(s.status)}</td><td>${esc(p.phase || "")}</td>
        <td>${f === null ? "" : `<div class="bar" title="${Math.round(100 * f)} %"><span style="width:${100 * f}%"></span></div>`}</td>
        <td class="num">${fmt(p.iteration)}</td><td class="num">${fmt(p.n_hf)}</td><td class="num">${fmt(p.n_lf)}</td>
        <td class="num" title="${esc(label(on))}">${fmt(best)} ${best === undefined ? "" : esc(unitOf(on) || "")}</td>
        <td>${esc(String(s.updated_at).slice(0, 19).replace("T", " "))}</td></tr>`);
      tr.addEventListener("click", e => { if (e.target.tagName !== "A") location.href = `/ui/studies/${s.id}`; });
      tb.appendChild(tr);
    }
    main.querySelector("#studies-count").textContent = `${body.count} studies of the team`;
    if (body.data.some(s => !TERMINAL.includes(s.status))) setTimeout(refresh, POLL_MS);
  }
  await refresh();
}

/* ------------------------------------------------------------------ study page */
async function pageStudy() {
  const id = document.body.dataset.studyId;
  const main = document.getElementById("main");
  main.innerHTML = `<h1 id="study-title">Study ${esc(id)}</h1>
    <section class="card" id="study-status"></section>
    <section class="card" id="optimum-card" hidden></section>
    <section class="card" id="pareto-card" hidden><h2>Pareto front</h2><div class="plot tall" id="plot-pareto"></div></section>
    <section class="card" id="history-card"><h2>Convergence history</h2><div class="grid">
      <div class="plot" id="plot-objective"></div><div class="plot" id="plot-constraint"></div>
      <div class="plot" id="plot-radius"></div></div>
      <h2>Design variables over the iterations</h2><div class="plot tall" id="plot-variables"></div></section>
    <section class="card" id="doe-card" hidden><h2>Evaluated design points (DOE map)</h2><div class="plot tall" id="plot-doe"></div></section>
    <section class="card" id="evals-card"><h2>High-fidelity evaluations</h2>
      <p class="muted">Click a row: its time series and PSDs, HF beside the study's DFSM at the same point and load case.</p>
      <div class="scroll"><table id="evals"><thead></thead><tbody></tbody></table></div>
      <div id="series-panel"></div></section>`;
  const state = {iterations: [], lastSeq: 0, study: null, evals: [], selected: null};

  async function refresh() {
    const s = await api(`/v1/studies/${id}`);
    state.study = s;
    const page = await api(`/v1/studies/${id}/iterations?after=${state.lastSeq}&limit=1000`);
    state.iterations = state.iterations.concat(page.data);
    if (page.data.length) state.lastSeq = page.data[page.data.length - 1].seq;
    drawStatus(s);
    drawHistory(s, state.iterations);
    await drawEvaluations(s, state);
    if (s.status === "done") await drawResult(s);
    if (!TERMINAL.includes(s.status)) setTimeout(refresh, POLL_MS);
  }
  await refresh();
}

function drawStatus(s) {
  const p = s.progress || {};
  document.getElementById("study-title").textContent = `Study ${s.id}: ${s.name}`;
  document.getElementById("study-status").innerHTML = `<div class="kv">
    <span>status</span><span id="study-state">${badge(s.status)} ${esc(p.phase || "")}</span>
    <span>kind / fidelity</span><span>${esc(s.kind)} / ${esc(s.fidelity)} (HF backend ${esc((s.spec.hf || {}).backend || "")})</span>
    <span>progress</span><span>iteration ${fmt(p.iteration)}, ${fmt(p.n_hf)} HF and ${fmt(p.n_lf)} LF evaluations${
      typeof p.radius === "number" ? `, trust radius ${fmt(p.radius, 3)}` : ""}</span>
    ${p.message ? `<span>message</span><span>${esc(p.message)}</span>` : ""}
    ${s.error ? `<span>error</span><span class="error">${esc(s.error)}</span>` : ""}
    <span>model</span><span>${s.model_id ? `<a href="/ui/models/${s.model_id}">DFSM model ${s.model_id}</a>` : "-"}</span></div>`;
}

function iterSeries(its, role, fid, pick) {
  const x = [], y = [];
  for (const it of its) {
    const v = (((it.payload || {}).values || {})[role] || {})[fid];
    const val = v ? pick(v) : null;
    if (val !== null && val !== undefined) { x.push(it.index); y.push(val); }
  }
  return {x, y};
}

function drawHistory(s, its) {
  if (s.kind === "ccd") { document.getElementById("history-card").hidden = true; return; }
  const on = objName(s.spec), cons = s.spec.constraints || [];
  const tr = [];
  const styles = {"center|high": {name: "HF at centre", mode: "lines+markers"},
                  "center|low": {name: "LF (corrected DFSM) at centre", mode: "lines+markers", line: {dash: "dot"}},
                  "candidate|high": {name: "HF at candidate", mode: "markers", marker: {symbol: "x", size: 9}},
                  "candidate|low": {name: "LF at candidate (predicted)", mode: "markers", marker: {symbol: "circle-open", size: 9}}};
  for (const key of Object.keys(styles)) {
    const [role, fid] = key.split("|");
    const d = iterSeries(its, role, fid, v => v.objective);
    if (d.x.length) tr.push(Object.assign({type: "scatter", x: d.x, y: d.y}, styles[key]));
  }
  if (!tr.length) {  // single-fidelity records without values: the merit
    tr.push({type: "scatter", mode: "lines+markers", name: "merit (scaled)", x: its.map(i => i.index), y: its.map(i => i.merit)});
  }
  plot("plot-objective", tr, {title: {text: `Objective ${on}`}, xaxis: {title: {text: "iteration"}, dtick: 1},
                               yaxis: {title: {text: label(on)}}});
  const ct = [], shapes = [];
  for (const c of cons) {
    for (const key of ["center|high", "center|low"]) {
      const [role, fid] = key.split("|");
      const d = iterSeries(its, role, fid, v => (v.constraints || {})[c.name]);
      if (d.x.length) ct.push(Object.assign({type: "scatter", x: d.x, y: d.y}, styles[key], {name: `${c.name}: ${styles[key].name}`}));
    }
    for (const b of ["upper", "lower"]) {
      if (typeof c[b] === "number") shapes.push({type: "line", xref: "paper", x0: 0, x1: 1, y0: c[b], y1: c[b],
                                                 line: {color: "#b3261e", dash: "dash", width: 1.5}});
    }
  }
  plot("plot-constraint", ct, {title: {text: cons.length ? `Constraint ${cons.map(c => c.name).join(", ")} (dashed: limit)` : "No constraint"},
                                xaxis: {title: {text: "iteration"}, dtick: 1},
                                yaxis: {title: {text: cons.length ? label(cons[0].name) : ""}}, shapes});
  const rad = its.filter(i => typeof i.radius === "number");
  plot("plot-radius", [{type: "scatter", mode: "lines+markers", name: "trust radius", x: rad.map(i => i.index), y: rad.map(i => i.radius),
                        line: {shape: "hv"}},
                       {type: "scatter", mode: "markers", name: "step accepted", x: its.filter(i => i.accepted).map(i => i.index),
                        y: its.filter(i => i.accepted).map(i => i.radius), marker: {color: "#1e7d32", size: 10, symbol: "star"}}],
       {title: {text: "Trust radius (unit box, infinity norm)"}, xaxis: {title: {text: "iteration"}, dtick: 1},
        yaxis: {title: {text: "radius [-]"}, rangemode: "tozero"}});
  // design variables: one row per variable, bounds dashed
  const vars = s.spec.variables || [];
  const vt = [], lay = {grid: {rows: Math.max(vars.length, 1), columns: 1, pattern: "independent"}, showlegend: true,
                         title: {text: "Centre (line) and candidate (x) per iteration; dashed: bounds"}, shapes: []};
  vars.forEach((v, k) => {
    const ax = k === 0 ? "" : String(k + 1);
    vt.push({type: "scatter", mode: "lines+markers", name: v.name, x: its.map(i => i.index), y: its.map(i => (i.center || {})[v.name]),
             xaxis: "x" + ax, yaxis: "y" + ax, showlegend: false});
    const c = its.filter(i => (i.payload || {}).candidate_x);
    vt.push({type: "scatter", mode: "markers", name: `${v.name} candidate`, x: c.map(i => i.index),
             y: c.map(i => i.payload.candidate_x[v.name]), marker: {symbol: "x", size: 8}, xaxis: "x" + ax, yaxis: "y" + ax, showlegend: false});
    lay["yaxis" + ax] = {title: {text: label(v.name, v.units || unitOf(v.name))}, range: [v.lower - 0.05 * (v.upper - v.lower), v.upper + 0.05 * (v.upper - v.lower)]};
    lay["xaxis" + ax] = {dtick: 1, title: {text: k === vars.length - 1 ? "iteration" : ""}};
    for (const b of [v.lower, v.upper]) lay.shapes.push({type: "line", xref: `x${ax} domain`, yref: "y" + ax, x0: 0, x1: 1, y0: b, y1: b,
                                                         line: {color: "#888", dash: "dash", width: 1}});
  });
  plot("plot-variables", vt, lay);
}

function optimumRows(opt, spec) {
  const base = opt.baseline || {}, bx = base.x || {}, on = objName(spec);
  const bounds = opt.at_bounds || {};
  const atBound = n => Array.isArray(bounds) ? bounds.includes(n) : (bounds && bounds[n]);
  let rows = "";
  for (const v of spec.variables || []) {
    const b = atBound(v.name);
    rows += `<tr><td>${esc(label(v.name, v.units || unitOf(v.name)))}</td><td class="num" data-var="${esc(v.name)}">${fmt(opt.x[v.name])}${
      b ? ` <span class="badge notconverged">at ${typeof b === "string" ? esc(b) : ""} bound</span>` : ""}</td>
      <td class="num">${fmt(bx[v.name])}</td><td class="num">[${fmt(v.lower)}, ${fmt(v.upper)}]</td></tr>`;
  }
  rows += `<tr><td><b>objective ${esc(label(on))}</b></td><td class="num" id="optimum-objective" data-value="${opt.objective}"><b>${fmt(opt.objective)}</b></td>
    <td class="num" id="baseline-objective" data-value="${base.objective}">${fmt(base.objective)}</td><td></td></tr>`;
  for (const c of spec.constraints || []) {
    const lim = [typeof c.lower === "number" ? `>= ${fmt(c.lower)}` : "", typeof c.upper === "number" ? `<= ${fmt(c.upper)}` : ""].filter(Boolean).join(", ");
    rows += `<tr><td>constraint ${esc(label(c.name))}</td><td class="num">${fmt((opt.constraints || {})[c.name])}</td>
      <td class="num">${fmt((base.constraints || {})[c.name])}</td><td class="num">${esc(lim)}</td></tr>`;
  }
  return rows;
}

async function drawResult(s) {
  if (s.kind === "ccd") return drawPareto(s);
  let opt;
  try { opt = await api(`/v1/studies/${s.id}/optimum`); } catch (e) { return; }
  const card = document.getElementById("optimum-card");
  card.hidden = false;
  const feasible = !!opt.feasible, imp = opt.improvement;
  const conv = "converged" in opt ? (opt.converged ? `<span class="badge done">converged</span>` : `<span class="badge notconverged">not converged</span>`) : "";
  card.innerHTML = `<h2 id="optimum-title">${feasible ? "Optimum" : "Best point - INFEASIBLE (no feasible point found)"}
      ${feasible ? "" : `<span class="badge infeasible">infeasible</span>`} ${conv}</h2>
    <p>${esc(opt.message || "")}</p>
    <p>Improvement over the baseline x0 (${esc((opt.baseline || {}).fidelity || opt.fidelity)} fidelity):
      <b id="optimum-improvement" data-value="${imp}">${imp === null || imp === undefined ? "-" : (100 * imp).toFixed(2) + " %"}</b>;
      ${fmt(opt.n_hf)} HF / ${fmt(opt.n_lf)} LF evaluations, ${fmt(opt.nit)} iterations.</p>
    <table id="optimum-table"><thead><tr><th>quantity</th><th class="num">optimum</th><th class="num">baseline x0</th><th class="num">bounds / limit</th></tr></thead>
      <tbody>${optimumRows(opt, s.spec)}</tbody></table>`;
}

async function drawPareto(s) {
  const body = await api(`/v1/studies/${s.id}/pareto`);
  const ccd = (s.progress || {}).ccd || {};
  const card = document.getElementById("pareto-card");
  card.hidden = false;
  const names = (s.spec.objectives || []).map(o => typeof o === "string" ? o : o.name);
  if (names.length < 2 || !body.data.length) { card.querySelector("h2").textContent = "Pareto front (none)"; return; }
  const [a, b] = names;
  const all = (ccd.points || []).filter(p => !p.on_front);
  const tr = [];
  if (all.length) tr.push({type: "scatter", mode: "markers", name: "dominated", x: all.map(p => p.objectives[a]), y: all.map(p => p.objectives[b]),
                           marker: {color: "#aab4c0", size: 8}, text: all.map(p => p.label)});
  const front = body.data.slice().sort((p, q) => p.objectives[a] - q.objectives[a]);
  tr.push({type: "scatter", mode: "lines+markers", name: "Pareto front", x: front.map(p => p.objectives[a]), y: front.map(p => p.objectives[b]),
           marker: {size: 11, color: "#0b6e99"}, text: front.map(p => p.label), line: {shape: "hv"}});
  plot("plot-pareto", tr, {title: {text: `${body.count} points on the combined front` + (all.length ? `, ${all.length} dominated` : "")},
                           xaxis: {title: {text: label(a)}}, yaxis: {title: {text: label(b)}}});
  const xs = [...new Set(front.flatMap(p => Object.keys(p.x || {})))];
  card.appendChild(el(`<div class="scroll"><table id="pareto-table"><thead><tr><th>label</th>${xs.map(x => `<th class="num">${esc(label(x))}</th>`).join("")}
    ${names.map(n => `<th class="num">${esc(label(n))}</th>`).join("")}</tr></thead><tbody>${front.map(p => `<tr><td>${esc(p.label)}</td>
    ${xs.map(x => `<td class="num">${fmt((p.x || {})[x])}</td>`).join("")}${names.map(n => `<td class="num">${fmt(p.objectives[n])}</td>`).join("")}</tr>`).join("")}
    </tbody></table></div>`));
}

async function drawEvaluations(s, state) {
  const page = await api(`/v1/studies/${s.id}/evaluations?limit=1000`);
  const evs = page.data.filter(e => e.fidelity === "high");
  if (evs.length === state.evals.length && evs.every((e, i) => e.state === state.evals[i].state)) return;
  state.evals = evs;
  const vars = (s.spec.variables || []).map(v => v.name);
  const ms = ["del", "gen_speed_std", "overspeed_ratio", "power_mean", "ptfm_pitch_max"];
  const t = document.getElementById("evals");
  t.querySelector("thead").innerHTML = `<tr><th class="num">seq</th><th class="num">id</th>${vars.map(v => `<th class="num">${esc(label(v))}</th>`).join("")}
    <th class="num">mean_wind [m/s]</th><th class="num">seed</th><th>state</th>${ms.map(m => `<th class="num">${esc(label(m))}</th>`).join("")}</tr>`;
  const tb = t.querySelector("tbody");
  tb.innerHTML = "";
  for (const e of evs) {
    const lc = e.load_case || {};
    const tr = el(`<tr class="clickable" data-eval="${e.id}"><td class="num">${e.seq}</td><td class="num">${e.id}</td>
      ${vars.map(v => `<td class="num">${fmt((e.design_point || {})[v])}</td>`).join("")}
      <td class="num">${fmt(lc.mean_wind)}</td><td class="num">${fmt(lc.seed)}</td><td>${badge(e.state)}${e.cached ? " (cached)" : ""}${
        e.reason ? ` <span class="error">${esc(e.reason)}</span>` : ""}</td>
      ${ms.map(m => `<td class="num">${fmt((e.metrics || {})[m])}</td>`).join("")}</tr>`);
    if (e.has_timeseries) tr.addEventListener("click", () => showSeries(s, e, tr));
    tb.appendChild(tr);
  }
  // DOE map: the evaluated points in the first two design variables
  const pts = new Map();
  for (const e of evs) {
    const k = JSON.stringify(vars.map(v => (e.design_point || {})[v]));
    if (!pts.has(k)) pts.set(k, {x: e.design_point, seq: e.seq, del: []});
    if (e.metrics && typeof e.metrics.del === "number") pts.get(k).del.push(e.metrics.del);
  }
  if (vars.length >= 2 && pts.size >= 2) {
    document.getElementById("doe-card").hidden = false;
    const P = [...pts.values()], sv = s.spec.variables;
    const mean = a => a.length ? a.reduce((p, q) => p + q, 0) / a.length : null;
    plot("plot-doe", [{type: "scatter", mode: "markers+text", x: P.map(p => p.x[vars[0]]), y: P.map(p => p.x[vars[1]]),
                       text: P.map(p => String(p.seq)), textposition: "top center", name: "HF points (label: first seq)",
                       marker: {size: 13, color: P.map(p => mean(p.del)), colorscale: "Viridis", showscale: true,
                                colorbar: {title: {text: label("del")}}}}],
         {title: {text: `${P.length} distinct HF design points (colour: mean per-case DEL)`},
          xaxis: {title: {text: label(vars[0])}, range: [sv[0].lower, sv[0].upper]},
          yaxis: {title: {text: label(vars[1])}, range: [sv[1].lower, sv[1].upper]}});
  }
}

const SERIES = ["gen_speed", "pitch", "twr_bs_my", "ptfm_pitch", "gen_power"];
async function showSeries(s, e, tr) {
  document.querySelectorAll("#evals tr.selected").forEach(r => r.classList.remove("selected"));
  tr.classList.add("selected");
  const panel = document.getElementById("series-panel");
  panel.innerHTML = `<h2 id="series-title">Evaluation ${e.id}: ${fmt((e.load_case || {}).mean_wind)} m/s, seed ${fmt((e.load_case || {}).seed)}</h2>
    <p class="muted" id="series-note">loading the HF run and the DFSM replay ...</p><div class="grid" id="series-grid"></div>`;
  const sig = SERIES.join(",");
  const [hf, psd, lf] = await Promise.all([
    api(`/v1/evaluations/${e.id}/timeseries?signals=${sig}&every=2`),
    api(`/v1/evaluations/${e.id}/psd?signals=${sig}`),
    api(`/v1/evaluations/${e.id}/dfsm?signals=${sig}&every=2`).catch(err => ({error: err.message}))]);
  document.getElementById("series-note").textContent = lf.error ? `DFSM replay not available: ${lf.error}` :
    "HF (the study's high-fidelity backend) and the study's DFSM with the vectorized ROSCO, same design point, wind and waves.";
  const grid = document.getElementById("series-grid");
  for (const n of SERIES) {
    if (!(n in hf.signals)) continue;
    grid.appendChild(el(`<div class="plot" id="ts-${n}"></div>`));
    grid.appendChild(el(`<div class="plot" id="psd-${n}"></div>`));
    const t = [{type: "scatter", mode: "lines", name: "HF", x: hf.time, y: hf.signals[n], line: {width: 1}}];
    if (!lf.error && lf.signals[n]) t.push({type: "scatter", mode: "lines", name: "DFSM", x: lf.time, y: lf.signals[n], line: {width: 1, dash: "dot"}});
    plot(`ts-${n}`, t, {title: {text: `${n}: time series`}, xaxis: {title: {text: "time [s]"}}, yaxis: {title: {text: label(n)}}});
    const u = unitOf(n);
    const p = [{type: "scatter", mode: "lines", name: "HF", x: psd.frequency, y: psd.signals[n]}];
    if (!lf.error && lf.psd && lf.psd.signals[n]) p.push({type: "scatter", mode: "lines", name: "DFSM", x: lf.psd.frequency, y: lf.psd.signals[n], line: {dash: "dot"}});
    plot(`psd-${n}`, p, {title: {text: `${n}: PSD (Welch)`}, xaxis: {title: {text: "frequency [Hz]"}},
                         yaxis: {title: {text: u ? `PSD [(${u})²/Hz]` : "PSD"}, type: "log"}});
  }
}

/* ------------------------------------------------------------------ models */
async function pageModels() {
  const main = document.getElementById("main");
  main.innerHTML = `<h1>Models</h1><section class="card"><table id="models"><thead><tr><th class="num">id</th><th>name</th><th>status</th>
    <th>bins [m/s]</th><th class="num">max Re(eig) on the grid [1/s]</th><th class="num">repaired bins</th><th>study</th><th>created</th></tr></thead><tbody></tbody></table></section>`;
  const body = await api("/v1/models?limit=200");
  const tb = main.querySelector("tbody");
  for (const m of body.data) {
    const s = m.summary || {};
    tb.appendChild(el(`<tr><td class="num">${m.id}</td><td><a href="/ui/models/${m.id}">${esc(m.name)}</a></td><td>${badge(m.status)}</td>
      <td>${esc((s.winds || []).map(w => fmt(w)).join(", "))}</td><td class="num">${fmt(s.max_real_eig_grid)}</td><td class="num">${fmt(s.repaired_bins)}</td>
      <td>${m.study_id ? `<a href="/ui/studies/${m.study_id}">${m.study_id}</a>` : "-"}</td><td>${esc(String(m.created_at).slice(0, 19).replace("T", " "))}</td></tr>`));
  }
}

async function pageModel() {
  const id = document.body.dataset.modelId;
  const main = document.getElementById("main");
  const m = await api(`/v1/models/${id}`);
  const rep = m.fit_report || {}, bins = rep.bins || [], s = m.summary || {};
  main.innerHTML = `<h1>Model ${m.id}: ${esc(m.name)}</h1><section class="card"><div class="kv">
      <span>status</span><span>${badge(m.status)} ${m.error ? `<span class="error">${esc(m.error)}</span>` : ""}</span>
      <span>bins</span><span>${bins.length} (${esc((s.winds || []).map(w => fmt(w)).join(", "))} m/s)</span>
      <span>stability</span><span id="model-stability">max Re(eig) over the scheduled range ${fmt(rep.max_real_eig_grid)} 1/s at ${fmt(rep.max_real_eig_at)} m/s
        (margin ${fmt(rep.margin)} 1/s): ${typeof rep.max_real_eig_grid === "number" && rep.max_real_eig_grid < 0 ? "stable" : "NOT stable"}</span>
      <span>construction</span><span>${fmt(s.construction_s)} s</span>
      <span>fingerprint</span><span><code>${esc(m.fingerprint || "-")}</code></span></div></section>
    <section class="card"><h2>Fit report per bin</h2><table id="bins"><thead><tr><th class="num">bin [m/s]</th><th class="num">runs</th>
      <th class="num">LS max Re [1/s]</th><th>repaired</th><th class="num">max Re [1/s]</th><th class="num">sim NRMSE</th>
      <th>oscillatory modes: frequency [Hz] (damping ratio)</th><th class="num">solve [s]</th></tr></thead><tbody></tbody></table></section>
    <section class="card"><h2>Modes and stability</h2><div class="grid"><div class="plot" id="plot-modes"></div><div class="plot" id="plot-eigs"></div></div></section>`;
  const tb = main.querySelector("#bins tbody");
  const mf = {x: [], y: [], z: [], t: []}, ev = {x: [], y: [], t: []};
  const mean = d => { const v = Object.values(d || {}); return v.length ? v.reduce((a, b) => a + b, 0) / v.length : null; };
  for (const b of bins) {
    const md = b.modes || {}, osc = [];
    (md.eigenvalues || []).forEach((e, k) => {
      ev.x.push(e[0]); ev.y.push(e[1]); ev.t.push(`${fmt(b.wind)} m/s`);
      if (e[1] > 0) { osc.push(`${fmt(md.frequency_hz[k], 3)} (${fmt(md.damping[k], 2)})`); mf.x.push(b.wind); mf.y.push(md.frequency_hz[k]); mf.z.push(md.damping[k]); }
    });
    tb.appendChild(el(`<tr><td class="num">${fmt(b.wind)}</td><td class="num">${fmt(b.n_runs)}</td><td class="num">${fmt(b.ls_max_real)}</td>
      <td>${b.repaired ? "yes" : "no"}</td><td class="num">${fmt(md.max_real)}</td><td class="num">${fmt(mean(b.sim_nrmse))}</td>
      <td>${esc(osc.join("  "))}</td><td class="num">${fmt(b.solve_s)}</td></tr>`));
  }
  plot("plot-modes", [{type: "scatter", mode: "markers", x: mf.x, y: mf.y, name: "modes", text: mf.z.map(z => `damping ${fmt(z, 3)}`),
                       marker: {size: 11, color: mf.z, colorscale: [[0, "#b3261e"], [0.5, "#f2c14e"], [1, "#1e7d32"]], cmin: 0, cmax: 0.3, showscale: true, colorbar: {title: {text: "damping [-]"}}}}],
       {title: {text: "Oscillatory modes per bin"}, xaxis: {title: {text: "bin mean wind [m/s]"}}, yaxis: {title: {text: "frequency [Hz]"}, type: "log"}});
  plot("plot-eigs", [{type: "scatter", mode: "markers", x: ev.x, y: ev.y, text: ev.t, name: "eigenvalues", marker: {size: 7}}],
       {title: {text: "Eigenvalues of A per bin (stable: left of the dashed line)"}, xaxis: {title: {text: "Re [1/s]"}}, yaxis: {title: {text: "Im [rad/s]"}},
        shapes: [{type: "line", yref: "paper", y0: 0, y1: 1, x0: -(rep.margin || 0), x1: -(rep.margin || 0), line: {color: "#b3261e", dash: "dash"}}]});
}

const PAGES = {studies: pageStudies, study: pageStudy, models: pageModels, model: pageModel};
const run = PAGES[document.body.dataset.page];
if (run) run().catch(e => {
  if (e.message === "401") return;
  const p = document.createElement("p");
  p.className = "error"; p.id = "page-error"; p.textContent = `error: ${e.message}`;
  document.getElementById("main").prepend(p);
});
