// The alwork report page: draws the JSON in #alwork-data (alwork.study.html_report) with
// the canvas API only, so that the page works from disk with no network.
"use strict";
(function () {
  const D = JSON.parse(document.getElementById("alwork-data").textContent);
  const app = document.getElementById("app");
  const PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
    "#bcbd22", "#17becf", "#393b79", "#637939"];
  const colorOf = {};
  (D.strategies || []).forEach((s, i) => { colorOf[s] = s === "full" ? "#000" : PALETTE[i % PALETTE.length]; });
  const color = (s) => colorOf[s] || "#555";
  const order = (s) => { const i = (D.strategies || []).indexOf(s); return i < 0 ? 1e9 : i; };  // random first, full last
  const cov = D.coverage;
  let covBox = null;  // the coverage table's box, redrawn when the viewer's seed or rule changes

  function el(tag, attrs, ...children) {
    const e = document.createElement(tag);
    for (const [k, v] of Object.entries(attrs || {})) {
      if (k === "text") e.textContent = v; else e.setAttribute(k, v);
    }
    for (const c of children) if (c) e.appendChild(typeof c === "string" ? document.createTextNode(c) : c);
    return e;
  }
  function section(title, id) {
    const s = el("section", { id: id });
    s.appendChild(el("h2", { text: title }));
    app.appendChild(s);
    return s;
  }
  function fmt(v, digits) {
    if (v === null || v === undefined) return "n/a";
    if (typeof v === "number") return Number.isInteger(v) ? String(v) : v.toFixed(digits === undefined ? 3 : digits);
    return String(v);
  }
  const score = (v) => (typeof v === "number" ? v.toPrecision(4) : "n/a");  // the gallery's 4 significant digits
  function records(t) {
    return t.rows.map((r) => Object.fromEntries(t.columns.map((c, i) => [c, r[i]])));
  }

  // -- header, verdicts and tables ------------------------------------------------------
  app.appendChild(el("p", { class: "meta", text: `Generated ${D.generated} by alwork ${D.alwork}; ` +
    `budget axis: acquired ${D.unit}; seeds ${D.seeds.join(", ") || "none"}.` }));
  if (D.verdicts.length) {
    const s = section("Verdicts", "verdicts");
    const ul = el("ul");
    D.verdicts.forEach((v) => ul.appendChild(el("li", { text: v })));
    s.appendChild(ul);
  }
  // A table shows the Markdown report's strings; each row keeps the stored values (the CSV's)
  // in data-row, aligned with the table's data-columns.
  function dataTable(name, title, t) {
    if (!t || !t.rows.length) return;
    const s = section(title, "section-" + name);
    const shown = t.display || t.rows.map((r) => r.map((v) => fmt(v, 4)));
    const cols = t.display_columns || t.columns;
    const table = el("table", { class: "data", id: "table-" + name, "data-columns": JSON.stringify(t.columns) });
    table.appendChild(el("tr", {}, ...cols.map((c) => el("th", { text: c }))));
    shown.forEach((row, i) => {
      const tr = el("tr", { "data-row": JSON.stringify(t.rows[i]) }, ...row.map((v) => el("td", { text: v })));
      table.appendChild(tr);
    });
    s.appendChild(table);
  }
  dataTable("paired", "Which rule saves labels: AUBC paired with random", D.tables.paired);
  dataTable("gate", "The gate: does each score rank the round-0 model's errors?", D.tables.gate);
  dataTable("paired_count", "Against counting (pre-registered): each primary paired with count", D.tables.paired_count);
  dataTable("paired_boxes", "Per acquired box (exploratory, seed-level)", D.tables.paired_boxes);
  dataTable("paired_ap", "AUBC on AP (exploratory, seed-level)", D.tables.paired_ap);
  dataTable("labels_saved", "Labels saved", D.tables.labels_saved);
  dataTable("plan", "Label budget plan", D.tables.plan);

  // -- learning curves --------------------------------------------------------------------
  const curveRows = records(D.curves);
  const metrics = D.curves.columns.filter((c) => c.includes(" "));
  if (curveRows.length && metrics.length) {
    const s = section("Learning curves", "section-curves");
    const mSel = el("select", { id: "curve-metric" });
    const preferred = ["test_urban f1@0.5", "test_urban f1@0.7", "test_urban ap"];
    preferred.filter((m) => metrics.includes(m)).concat(metrics.filter((m) => !preferred.includes(m)))
      .forEach((m) => mSel.appendChild(el("option", { value: m, text: m })));
    mSel.value = metrics.includes(preferred[0]) ? preferred[0] : metrics[0];
    const xSel = el("select", { id: "curve-axis" });
    ["acquired_frames", "acquired_boxes"].forEach((a) => xSel.appendChild(el("option", { value: a, text: a.replace("_", " ") })));
    xSel.value = D.axis;
    s.appendChild(el("div", { class: "controls" }, el("label", {}, "metric ", mSel), el("label", {}, "x ", xSel)));
    const canvas = el("canvas", { id: "curve-canvas", width: 860, height: 420 });
    const tip = el("div", { id: "curve-tip" });
    s.appendChild(el("div", { class: "curve-wrap" }, canvas, tip));
    s.appendChild(el("p", { class: "note", text: "Lines: mean over seeds at each round; bands: min to max over " +
      "seeds; dots: each seed's round (hover for its numbers); dashed: the full-pool reference (mean over seeds)." }));
    let hits = [];
    // The hover targets, also on the canvas element so that a test can find a dot.
    const draw = () => { hits = drawCurves(canvas, curveRows, mSel.value, xSel.value); canvas.hits = hits; };
    mSel.onchange = draw; xSel.onchange = draw;
    draw();
    canvas.addEventListener("mousemove", (ev) => {
      const r = canvas.getBoundingClientRect();
      const x = (ev.clientX - r.left) * canvas.width / r.width, y = (ev.clientY - r.top) * canvas.height / r.height;
      let best = null, bestD = 64;
      for (const h of hits) { const d = (h.x - x) ** 2 + (h.y - y) ** 2; if (d < bestD) { best = h; bestD = d; } }
      if (!best) { tip.style.display = "none"; return; }
      const p = best.row;
      tip.textContent = `${p.strategy}, seed ${p.seed}, round ${p.round}\n${fmt(p.acquired_frames)} frames, ` +
        `${fmt(p.acquired_boxes)} boxes acquired\n${mSel.value} = ${fmt(p[mSel.value])}`;
      tip.style.display = "block";
      tip.style.left = (best.x * r.width / canvas.width + 12) + "px";
      tip.style.top = (best.y * r.height / canvas.height + 12) + "px";
    });
    canvas.addEventListener("mouseleave", () => { tip.style.display = "none"; });
  }

  function drawCurves(canvas, rows, metric, axis) {
    const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
    const L = 60, R = 150, T = 15, B = 45;
    ctx.clearRect(0, 0, W, H);
    const pts = rows.filter((r) => r[metric] !== null && r.strategy !== "full");
    const full = rows.filter((r) => r[metric] !== null && r.strategy === "full");
    const refBySeed = {};
    full.forEach((r) => { if (!(r.seed in refBySeed) || r.round >= refBySeed[r.seed].round) refBySeed[r.seed] = r; });
    const refs = Object.values(refBySeed).map((r) => r[metric]);
    const ref = refs.length ? refs.reduce((a, b) => a + b, 0) / refs.length : null;
    const xs = pts.map((r) => r[axis]), ys = pts.map((r) => r[metric]).concat(ref === null ? [] : [ref]);
    if (!xs.length) return [];
    const x0 = 0, x1 = Math.max(1, ...xs), y0 = Math.min(0, ...ys), y1 = Math.max(...ys) * 1.05 || 1;
    const sx = (v) => L + (v - x0) / (x1 - x0) * (W - L - R), sy = (v) => H - B - (v - y0) / (y1 - y0) * (H - T - B);
    ctx.strokeStyle = "#888"; ctx.fillStyle = "#333"; ctx.font = "12px sans-serif"; ctx.lineWidth = 1;
    ctx.beginPath(); ctx.moveTo(L, T); ctx.lineTo(L, H - B); ctx.lineTo(W - R, H - B); ctx.stroke();
    // Ticks at 1, 2 or 5 times a power of ten, about five per axis.
    const step = (span) => { const p = 10 ** Math.floor(Math.log10(span / 5)), f = span / 5 / p;
      return p * (f < 1.5 ? 1 : f < 3.5 ? 2 : 5); };
    const label = (v, st) => (st >= 1 ? String(Math.round(v)) : v.toFixed(Math.min(4, Math.ceil(-Math.log10(st)))));
    const yt = step(y1 - y0), xt = step(x1 - x0);
    for (let v = Math.ceil(y0 / yt) * yt; v <= y1 + 1e-9; v += yt) ctx.fillText(label(v, yt), 8, sy(v) + 4);
    for (let v = Math.ceil(x0 / xt) * xt; v <= x1 + 1e-9; v += xt) ctx.fillText(label(v, xt), sx(v) - 8, H - B + 16);
    ctx.fillText(axis.replace("_", " "), (W - R) / 2, H - 8);
    const hits = [];
    const strategies = [...new Set(pts.map((r) => r.strategy))];
    strategies.forEach((s, k) => {
      const own = pts.filter((r) => r.strategy === s);
      const rounds = [...new Set(own.map((r) => r.round))].sort((a, b) => a - b);
      const agg = rounds.map((rd) => {
        const at = own.filter((r) => r.round === rd), v = at.map((r) => r[metric]), x = at.map((r) => r[axis]);
        return { x: x.reduce((a, b) => a + b, 0) / x.length, mean: v.reduce((a, b) => a + b, 0) / v.length,
          lo: Math.min(...v), hi: Math.max(...v) };
      });
      ctx.globalAlpha = 0.15; ctx.fillStyle = color(s); ctx.beginPath();
      agg.forEach((a, i) => (i ? ctx.lineTo(sx(a.x), sy(a.hi)) : ctx.moveTo(sx(a.x), sy(a.hi))));
      agg.slice().reverse().forEach((a) => ctx.lineTo(sx(a.x), sy(a.lo)));
      ctx.closePath(); ctx.fill(); ctx.globalAlpha = 1;
      ctx.strokeStyle = color(s); ctx.lineWidth = 2; ctx.beginPath();
      agg.forEach((a, i) => (i ? ctx.lineTo(sx(a.x), sy(a.mean)) : ctx.moveTo(sx(a.x), sy(a.mean))));
      ctx.stroke();
      own.forEach((r) => {
        const h = { x: sx(r[axis]), y: sy(r[metric]), row: r };
        ctx.fillStyle = color(s); ctx.beginPath(); ctx.arc(h.x, h.y, 2.5, 0, 2 * Math.PI); ctx.fill();
        hits.push(h);
      });
      ctx.fillStyle = color(s); ctx.fillRect(W - R + 12, T + 16 * k, 12, 10);
      ctx.fillStyle = "#333"; ctx.fillText(s, W - R + 28, T + 9 + 16 * k);
    });
    if (ref !== null) {
      ctx.setLineDash([6, 4]); ctx.strokeStyle = "#000"; ctx.lineWidth = 1.5; ctx.beginPath();
      ctx.moveTo(L, sy(ref)); ctx.lineTo(W - R, sy(ref)); ctx.stroke(); ctx.setLineDash([]);
      ctx.fillStyle = "#000"; ctx.fillText(`full pool ${ref.toFixed(3)}`, W - R + 12, T + 16 * strategies.length + 9);
    }
    return hits;
  }

  // -- the picks viewer -----------------------------------------------------------------
  if (D.queues.length) {
    const s = section("What each rule picked", "section-viewer");
    const seeds = [...new Set(D.queues.map((q) => q.seed))];
    const seedSel = el("select", { id: "viewer-seed" }), roundSel = el("select", { id: "viewer-round" });
    const ruleSel = el("select", { id: "viewer-rule" });
    seeds.forEach((v) => seedSel.appendChild(el("option", { value: v, text: v })));
    s.appendChild(el("div", { class: "controls" }, el("label", {}, "seed ", seedSel), el("label", {}, "round ", roundSel),
      el("label", {}, "rule ", ruleSel)));
    const list = el("div", { id: "pick-list" });
    const bev = el("canvas", { id: "bev-canvas", width: 560, height: 640 });
    const info = el("div", { id: "frame-info" });
    s.appendChild(el("div", { class: "viewer" }, list, bev, info));
    s.appendChild(el("p", { class: "note", text: `Points: one per occupied ${"0.2"} m cell (subsampled); green: ` +
      "ground-truth vehicles (dotted: ignored); coloured: the detections of the model that scored the round, by " +
      `their MI (recomputed for the ${D.detect_top} best-ranked picks of each queue of seed ${D.seeds[0]}); rings ` +
      "every 10 m; the ego " +
      "vehicle at the origin, facing up (+x)." }));
    const fill = (sel, values) => {
      const keep = sel.value; sel.innerHTML = "";
      values.forEach((v) => sel.appendChild(el("option", { value: v, text: v })));
      if (values.map(String).includes(keep)) sel.value = keep;
    };
    const queueOf = () => D.queues.find((q) => String(q.seed) === seedSel.value &&
      String(q.round) === roundSel.value && q.strategy === ruleSel.value);
    const refreshRounds = () => {
      fill(roundSel, [...new Set(D.queues.filter((q) => String(q.seed) === seedSel.value).map((q) => q.round))]);
      refreshRules();
    };
    const refreshRules = () => {
      fill(ruleSel, D.queues.filter((q) => String(q.seed) === seedSel.value && String(q.round) === roundSel.value)
        .map((q) => q.strategy).sort((a, b) => order(a) - order(b)));
      refreshList();
    };
    const refreshList = () => {
      const q = queueOf(); list.innerHTML = "";
      if (!q) return;
      q.picks.forEach((p, i) => {
        const f = D.frames[p.ref] || {};
        const b = el("button", { "data-ref": p.ref, text: `#${p.rank} ${f.key || p.ref}  ${score(p.score)}` });
        b.onclick = () => show(q, i);
        list.appendChild(b);
      });
      show(q, 0);
      drawCoverage();
    };
    seedSel.onchange = refreshRounds; roundSel.onchange = refreshRules; ruleSel.onchange = refreshList;

    function show(q, i) {
      const p = q.picks[i], f = D.frames[p.ref] || {};
      [...list.children].forEach((b, k) => b.classList.toggle("active", k === i));
      const det = D.detections[`${q.experiment}|${q.round}|${p.ref}`];
      drawBev(bev, f, det);
      info.innerHTML = "";
      info.setAttribute("data-ref", p.ref);
      const line = (k, v, id) => info.appendChild(el("div", id ? { id: id } : {}, el("b", { text: k + ": " }), String(v)));
      line("frame", f.key || p.ref, "frame-key");
      line("score", score(p.score), "frame-score");
      line("rank", `${p.rank} of ${q.picks.length} (${q.strategy})`);
      line("drive", f.drive === null || f.drive === undefined ? "none (i.i.d.)" : f.drive);
      line("scenario", f.scenario || "n/a");
      line("domain", f.domain || "n/a");
      line("boxes", f.n_boxes === null || f.n_boxes === undefined ? "n/a" : f.n_boxes);
      line("detections", det ? `${det.boxes.length} (max MI ${fmt(Math.max(0, ...det.mi), 4)})` : "not computed");
      const ranks = (D.ranks[`${q.seed}|${q.round}`] || {})[p.ref] || {};
      const t = el("table", { class: "data", id: "other-ranks" },
        el("tr", {}, el("th", { text: "rule" }), el("th", { text: "queue rank" }), el("th", { text: "score rank" })));
      Object.entries(ranks).forEach(([rule, r]) => t.appendChild(el("tr", {}, el("td", { text: rule }),
        el("td", { text: r.rank === null ? "not picked" : String(r.rank) }),
        el("td", { text: r.score_rank === null ? "n/a" : `${r.score_rank} of ${r.of}` }))));
      info.appendChild(el("p", { text: "This frame under each rule (same seed and round):" }));
      info.appendChild(t);
    }
    fill(roundSel, []);
    refreshRounds();
  }

  function decodePoints(b64) {
    const bin = atob(b64 || ""), n = bin.length >> 1, out = new Float32Array(n);
    for (let i = 0; i < n; i++) {
      let v = bin.charCodeAt(2 * i) | (bin.charCodeAt(2 * i + 1) << 8);
      if (v >= 32768) v -= 65536;
      out[i] = v / D.point_scale;
    }
    return out;
  }
  function miColor(t) {  // 0 -> dark purple, 1 -> yellow (a plasma-like ramp)
    const stops = [[13, 8, 135], [126, 3, 168], [204, 71, 120], [248, 149, 64], [240, 249, 33]];
    const x = Math.max(0, Math.min(1, t)) * (stops.length - 1), i = Math.min(stops.length - 2, Math.floor(x)), f = x - i;
    const c = stops[i].map((v, k) => Math.round(v + (stops[i + 1][k] - v) * f));
    return `rgb(${c[0]},${c[1]},${c[2]})`;
  }
  function drawBev(canvas, frame, det) {
    const ctx = canvas.getContext("2d"), W = canvas.width, H = canvas.height;
    const g = D.grid || { x_range: [0, 70], y_range: [-40, 40] };
    const scale = Math.min((H - 40) / (g.x_range[1] - g.x_range[0]), W / (g.y_range[1] - g.y_range[0]));
    // x forward is up, y (left) is to the left, as seen from above the car.
    const px = (x, y) => [W / 2 - (y - (g.y_range[0] + g.y_range[1]) / 2) * scale, H - 30 - (x - g.x_range[0]) * scale];
    ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, W, H);
    ctx.strokeStyle = "#ccd"; ctx.lineWidth = 1; ctx.fillStyle = "#99a"; ctx.font = "11px sans-serif";
    const [ox, oy] = px(0, 0);
    for (let r = 10; r <= g.x_range[1]; r += 10) {
      ctx.beginPath(); ctx.arc(ox, oy, r * scale, 0, 2 * Math.PI); ctx.stroke();
      ctx.fillText(`${r} m`, ox + 3, oy - r * scale + 12);
    }
    const pts = decodePoints(frame.points);
    ctx.fillStyle = "#555";
    for (let i = 0; i + 1 < pts.length; i += 2) { const [u, v] = px(pts[i], pts[i + 1]); ctx.fillRect(u, v, 1.5, 1.5); }
    const outline = (b, stroke, width, dash) => {
      const [x, y, l, w, yaw] = b, c = Math.cos(yaw), s = Math.sin(yaw);
      const corners = [[l / 2, w / 2], [-l / 2, w / 2], [-l / 2, -w / 2], [l / 2, -w / 2]]
        .map(([a, d]) => px(x + a * c - d * s, y + a * s + d * c));
      ctx.strokeStyle = stroke; ctx.lineWidth = width; ctx.setLineDash(dash || []); ctx.beginPath();
      corners.forEach(([u, v], i) => (i ? ctx.lineTo(u, v) : ctx.moveTo(u, v))); ctx.closePath(); ctx.stroke();
      const [fu, fv] = px(x + l / 2 * c, y + l / 2 * s), [cu, cv] = px(x, y);
      ctx.beginPath(); ctx.moveTo(cu, cv); ctx.lineTo(fu, fv); ctx.stroke(); ctx.setLineDash([]);
    };
    (frame.gt || []).forEach((b, i) => outline(b, "#2ca02c", 1.5, frame.gt_ignored && frame.gt_ignored[i] ? [2, 3] : null));
    if (det && det.boxes.length) {
      const top = Math.max(1e-6, ...det.mi);
      det.mi.map((m, i) => [m, i]).sort((a, b) => a[0] - b[0])
        .forEach(([m, i]) => outline(det.boxes[i], miColor(m / top), 2));
      for (let k = 0; k <= 20; k++) { ctx.fillStyle = miColor(k / 20); ctx.fillRect(W - 130 + 5 * k, 8, 5, 10); }
      ctx.fillStyle = "#333"; ctx.fillText(`MI 0 .. ${top.toFixed(3)} nats`, W - 130, 32);
    }
    outline([0, 0, 4.2, 1.8, 0], "#1f77b4", 2);  // the ego vehicle
    ctx.fillStyle = "#333"; ctx.fillText(frame.key || "", 8, 16);
  }

  // -- drive coverage and the mix -----------------------------------------------------------
  if (cov && cov.runs.length) {
    const s = section("Drive coverage per round", "section-coverage");
    s.appendChild(el("p", { class: "note", text: "Frames each round took from each drive of the pool, for the seed and " +
      "rule chosen above (the last row: the drive's frames in the pool)." }));
    covBox = el("div", { id: "coverage" });
    s.appendChild(covBox);
    drawCoverage();
  }
  function drawCoverage() {
    if (!covBox) return;
    const seed = document.getElementById("viewer-seed"), rule = document.getElementById("viewer-rule");
    const runs = cov.runs.filter((r) => (!seed || String(r.seed) === seed.value) && (!rule || r.strategy === rule.value));
    const pool = cov.pool[seed ? seed.value : Object.keys(cov.pool)[0]] || {};
    const drives = cov.drives.filter((d) => d in pool || runs.some((r) => d in r.drives));
    const t = el("table", { class: "data" }, el("tr", {}, el("th", { text: "round" }), ...drives.map((d) => el("th", { text: d }))));
    runs.sort((a, b) => a.round - b.round).forEach((r) => t.appendChild(el("tr", {}, el("td", { text: String(r.round) }),
      ...drives.map((d) => {
        const n = r.drives[d] || 0, share = pool[d] ? n / pool[d] : 0;
        return el("td", { text: n ? String(n) : "", style: `background: rgba(214,39,40,${(0.15 + 0.7 * share) * (n > 0)})` });
      }))));
    t.appendChild(el("tr", {}, el("td", { text: "pool" }), ...drives.map((d) => el("td", { text: String(pool[d] || 0) }))));
    covBox.innerHTML = ""; covBox.appendChild(t);
  }
  const mix = D.mix;
  if (mix && mix.rows && mix.rows.length) {
    const s = section("Class and distance mix against the pool", "section-mix");
    const bars = (title, labels, key) => {
      s.appendChild(el("h3", { text: title }));
      const t = el("table", { class: "data" }, el("tr", {}, el("th", { text: "" }), ...labels.map((c) => el("th", { text: c }))));
      const cell = (r, v) => {
        if (v === null) return el("td", { text: "n/a" });
        const c = r.strategy === "pool" ? "#bbb" : color(r.strategy), w = (100 * v).toFixed(1);
        return el("td", { class: "bar", text: w + "%", style: `background-image: linear-gradient(to right, ${c} ${w}%, ` +
          `transparent ${w}%); background-size: 100% 30%; background-position: bottom;` });
      };
      mix.rows.forEach((r) => t.appendChild(el("tr", {}, el("td", { text: r.strategy }), ...r[key].map((v) => cell(r, v)))));
      s.appendChild(t);
    };
    bars("Share of each class among the objects of the acquired frames", mix.classes, "class_share");
    bars("Share of the vehicles in each distance band (m)", mix.distance_bins, "distance_share");
  }
  if (D.notes.length) {
    const s = section("Notes", "notes");
    const ul = el("ul");
    D.notes.forEach((n) => ul.appendChild(el("li", { text: n })));
    s.appendChild(ul);
  }
})();
