// vlndist trajectory viewer: draws a scan's navigation graph from above and replays an episode on it, step
// by step, as the trajectory tree grows (pursuing path, deprecated branches, numbered moves, gold path and
// goal circle). Data comes from the same server: v1/scans, v1/graph, v1/episodes, v1/navigate (relative
// URLs, so the page works under any root path). No external scripts.
"use strict";
(function () {
  const $ = (id) => document.getElementById(id);
  const SVG = "http://www.w3.org/2000/svg";
  const FLOOR_GAP = 3.0; // metres between floors drawn side by side
  const S = { graph: null, layout: null, episodes: [], episode: null, tree: [], moves: [], start: null, step: 0,
              timer: null, results: [], source: null };

  // --- server calls ------------------------------------------------------------------------------------
  function headers(json) {
    const h = { Accept: "application/json" };
    const token = $("token").value.trim();
    if (token) h.Authorization = "Bearer " + token;
    if (json) h["Content-Type"] = "application/json";
    return h;
  }
  async function api(path, body) {
    const opts = body === undefined ? { headers: headers(false) }
                                    : { method: "POST", headers: headers(true), body: JSON.stringify(body) };
    const r = await fetch(path, opts);
    let data = null;
    try { data = await r.json(); } catch (e) { data = null; }
    if (!r.ok) {
      const msg = data && data.error ? data.error.message : r.status + " " + r.statusText;
      throw new Error(msg);
    }
    return data;
  }
  function status(text, error) {
    const el = $("status");
    el.textContent = text || "";
    el.className = error ? "error" : "";
  }
  async function guarded(fn) {
    try { await fn(); } catch (e) { status(e.message, true); }
  }

  // --- the map -----------------------------------------------------------------------------------------
  function el(name, attrs, parent) {
    const e = document.createElementNS(SVG, name);
    for (const k in attrs) e.setAttribute(k, attrs[k]);
    if (parent) parent.appendChild(e);
    return e;
  }
  function layout(g) {
    const xs = g.positions.map((p) => p[0]);
    const xmin = Math.min(...xs), xmax = Math.max(...xs);
    const shift = xmax - xmin + FLOOR_GAP;
    const xy = g.positions.map((p, i) => [p[0] + g.floors[i] * shift, -p[1]]);
    const index = new Map(g.viewpoints.map((v, i) => [v, i]));
    return { xy, index, shift, xmin };
  }
  function drawGraph(g) {
    const svg = $("map");
    svg.innerHTML = "";
    const L = layout(g);
    S.layout = L;
    const X = L.xy.map((p) => p[0]), Y = L.xy.map((p) => p[1]);
    const pad = 2.0;
    const x0 = Math.min(...X) - pad, y0 = Math.min(...Y) - pad;
    svg.setAttribute("viewBox", `${x0} ${y0} ${Math.max(...X) - x0 + pad} ${Math.max(...Y) - y0 + pad}`);
    const base = el("g", { id: "base" }, svg);
    const nfloors = Math.max(0, ...g.floors) + 1;
    for (let f = 0; f < nfloors && nfloors > 1; f++) {
      const t = el("text", { class: "floor-label", x: L.xmin + f * L.shift, y: y0 + 1.2, "font-size": 0.8 }, base);
      t.textContent = "floor " + f;
    }
    for (const [i, j] of g.edges) {
      el("line", { class: "edge", x1: L.xy[i][0], y1: L.xy[i][1], x2: L.xy[j][0], y2: L.xy[j][1],
                   "stroke-width": 0.05 }, base);
    }
    g.viewpoints.forEach((v, i) => {
      const c = el("circle", { class: "node" + (g.included[i] ? "" : " excluded"), cx: L.xy[i][0], cy: L.xy[i][1],
                               r: 0.12, "stroke-width": 0.03, "data-viewpoint": v }, base);
      el("title", {}, c).textContent = v;
      c.addEventListener("click", () => { $("start").value = v; S.start = v; S.episode = null; drawStep(); });
    });
    el("g", { id: "overlay" }, svg);
    svg.dataset.scan = g.scan;
  }
  function pt(v) {
    const i = S.layout.index.get(v);
    return i === undefined ? null : S.layout.xy[i];
  }
  function polyline(vps, attrs, parent) {
    const pts = vps.map(pt).filter((p) => p);
    return el("polyline", { points: pts.map((p) => p.join(",")).join(" "), ...attrs }, parent);
  }
  function arrow(a, b, cls, parent) {
    const p = pt(a), q = pt(b);
    if (!p || !q) return;
    el("line", { class: cls, x1: p[0], y1: p[1], x2: q[0], y2: q[1], "stroke-width": cls === "pursue" ? 0.14 : 0.08,
                 "marker-end": `url(#head-${cls})` }, parent);
  }
  function markers(svg) {
    const defs = el("defs", {}, svg);
    for (const [cls, color] of [["pursue", "#1e88e5"], ["deprecated", "#e57373"]]) {
      const m = el("marker", { id: "head-" + cls, viewBox: "0 0 10 10", refX: 9, refY: 5, markerWidth: 4,
                               markerHeight: 4, orient: "auto-start-reverse" }, defs);
      el("path", { d: "M 0 0 L 10 5 L 0 10 z", fill: color }, m);
    }
  }

  // --- an episode as moves on a trajectory tree ---------------------------------------------------------
  // S.tree: nodes {viewpoint, parent} (node 0 the start); each move k has the agent's node after it
  // (S.moves[k].node) and the viewpoints it walks. A policy run brings the server's tree and each decision's
  // node; a results file brings only the walk, read as a tree: a hop to the viewpoint
  // of the current node's parent goes back up, a hop to one of its children goes down that branch, any other
  // hop adds a child (as the env grows its tree).
  function treeFromWalk(vps) {
    const nodes = [{ viewpoint: vps[0], parent: -1 }], moves = [];
    let at = 0;
    for (let i = 1; i < vps.length; i++) {
      if (vps[i] === vps[i - 1]) continue;
      const up = nodes[at].parent;
      const child = nodes.findIndex((n) => n.parent === at && n.viewpoint === vps[i]);
      if (up >= 0 && nodes[up].viewpoint === vps[i]) at = up;
      else if (child >= 0) at = child;  // back down a branch already walked
      else { nodes.push({ viewpoint: vps[i], parent: at }); at = nodes.length - 1; }
      moves.push({ walk: [vps[i]], stop: false, node: at });
    }
    moves.push({ walk: [], stop: true, node: at });
    return { nodes, moves };
  }
  function treeAt(t) {
    const here = t > 0 ? S.moves[t - 1].node : 0;
    let shown = 0;
    for (const m of S.moves.slice(0, t)) shown = Math.max(shown, m.node);
    const pursuing = new Set();
    for (let n = here; n >= 0; n = S.tree[n].parent) pursuing.add(n);
    return { here, shown, pursuing };
  }
  function drawStep() {
    const svg = $("map");
    const ov = document.getElementById("overlay");
    if (!ov || !S.graph) return;
    ov.innerHTML = "";
    markers(ov);
    const ep = S.episode;
    const gold = ep && ep.gold && ep.scan === S.graph.scan ? ep.gold : null;
    if (gold) {
      const g = pt(gold[gold.length - 1]);
      if (g) el("circle", { class: "goal", cx: g[0], cy: g[1], r: S.graph.success_distance, "stroke-width": 0.05 }, ov);
      polyline(gold, { class: "gold", "stroke-width": 0.35 }, ov);
    }
    const start = S.start && pt(S.start);
    if (S.tree.length === 0 && S.start) S.tree = [{ viewpoint: S.start, parent: -1 }];
    svg.dataset.step = String(S.step);
    svg.dataset.moves = String(S.moves.length);
    if (!start) { info(); return; }
    const tree = treeAt(S.step);
    let pursuing = 0, deprecated = 0;
    for (let n = 1; n <= tree.shown; n++) {
      const on = tree.pursuing.has(n);
      arrow(S.tree[S.tree[n].parent].viewpoint, S.tree[n].viewpoint, on ? "pursue" : "deprecated", ov);
      on ? pursuing++ : deprecated++;
    }
    svg.dataset.pursuing = String(pursuing);
    svg.dataset.deprecated = String(deprecated);
    let n = 0;
    const labelled = new Map();  // viewpoint -> labels so far: a viewpoint reached twice gets two, side by side
    S.moves.slice(0, S.step).forEach((m, k) => {
      if (m.stop) return;
      const v = S.tree[m.node].viewpoint, q = pt(v);
      if (!q) return;
      n++;
      const dx = 0.32 + 0.56 * (labelled.get(v) || 0);
      labelled.set(v, (labelled.get(v) || 0) + 1);
      const g = el("g", { class: "move", "data-order": k + 1 }, ov);
      el("circle", { class: "order", cx: q[0] + dx, cy: q[1] - 0.32, r: 0.26, "stroke-width": 0.03 }, g);
      el("text", { class: "order-text", x: q[0] + dx, y: q[1] - 0.32, "font-size": 0.3 }, g).textContent = String(k + 1);
    });
    svg.dataset.numbered = String(n);
    el("rect", { class: "start", x: start[0] - 0.25, y: start[1] - 0.25, width: 0.5, height: 0.5 }, ov);
    const hereVp = S.tree[tree.here].viewpoint;
    const h = pt(hereVp);
    const stopped = S.step > 0 && S.step === S.moves.length && S.moves[S.moves.length - 1].stop;
    if (h) el("circle", { class: stopped ? "here stop" : "here", cx: h[0], cy: h[1], r: 0.22, "stroke-width": 0.05 }, ov);
    svg.dataset.here = hereVp;
    info(hereVp, stopped);
  }
  function info(here, stopped) {
    const n = S.moves.length;
    $("slider").max = String(n);
    $("slider").value = String(S.step);
    $("stepinfo").textContent = n ? `step ${S.step} of ${n}` + (here ? ` at ${here}` : "") + (stopped ? " (stopped)" : "")
                                  : "no episode yet";
    const items = $("moves").children;
    for (let k = 0; k < items.length; k++) items[k].className = k === S.step - 1 ? "current" : "";
  }
  function listMoves() {
    const ol = $("moves");
    ol.innerHTML = "";
    for (const m of S.moves) {
      const li = document.createElement("li");
      li.textContent = m.stop ? "STOP" : "\u2192 " + m.walk[m.walk.length - 1] + (m.walk.length > 1 ? ` (${m.walk.length} hops)` : "") +
                       (m.p !== undefined ? `  p=${m.p.toFixed(2)}` : "");
      ol.appendChild(li);
    }
  }
  function show(tree, moves, start, step) {
    stop();
    S.tree = tree.length ? tree : [{ viewpoint: start, parent: -1 }];
    S.moves = moves;
    S.start = start;
    S.step = step === undefined ? moves.length : step;
    listMoves();
    drawStep();
  }
  function go(t) { S.step = Math.max(0, Math.min(S.moves.length, t)); drawStep(); }
  function stop() { if (S.timer) { clearInterval(S.timer); S.timer = null; $("play").textContent = "play"; } }
  function play() {
    if (S.timer) return stop();
    if (S.step >= S.moves.length) go(0);
    $("play").textContent = "pause";
    S.timer = setInterval(() => { go(S.step + 1); if (S.step >= S.moves.length) stop(); }, 600);
  }

  // --- loading ---------------------------------------------------------------------------------------
  async function loadScan(scan) {
    if (S.graph && S.graph.scan === scan) return;
    S.graph = await api("v1/graph?scan=" + encodeURIComponent(scan));
    $("scan").value = scan;
    drawGraph(S.graph);
  }
  async function loadSplit(split) {
    const base = `v1/episodes?split=${encodeURIComponent(split)}&limit=1000`;
    let page = await api(base);
    S.episodes = page.episodes.slice();
    while (S.episodes.length < page.total && page.episodes.length) {  // every page: a results file may name any
      page = await api(`${base}&offset=${S.episodes.length}`);
      S.episodes.push(...page.episodes);
    }
    const sel = $("episode");
    sel.innerHTML = "";
    for (const e of S.episodes) {
      const o = document.createElement("option");
      o.value = e.instr_id;
      o.textContent = `${e.instr_id}: ${e.instruction.slice(0, 50)}`;
      sel.appendChild(o);
    }
    status(`${S.episodes.length} episodes in ${split}`);
    if (S.episodes.length) await pickEpisode(S.episodes[0].instr_id);
  }
  async function pickEpisode(id) {
    const e = S.episodes.find((x) => x.instr_id === id);
    if (!e) return;
    S.episode = e;
    $("episode").value = id;
    await loadScan(e.scan);
    $("start").value = e.start;
    $("heading").value = e.heading.toFixed(3);
    $("instruction").value = e.instruction;
    show([], [], e.start, 0);
    matchResult();
  }
  async function run() {
    const body = { scan: $("scan").value, viewpoint: $("start").value.trim(), heading: parseFloat($("heading").value) || 0,
                   instruction: $("instruction").value };
    if ($("space").value) body.action_space = $("space").value;
    if (S.episode && (S.episode.start !== body.viewpoint || S.episode.scan !== body.scan)) S.episode = null;
    status("running the policy...");
    await loadScan(body.scan);
    const ans = await api("v1/navigate", body);
    const moves = ans.decisions.map((d) => ({ walk: d.walk, stop: d.stop, p: d.candidate.probability, node: d.node }));
    S.source = "policy";
    show(ans.tree.map((n) => ({ viewpoint: n.viewpoint, parent: n.parent })), moves, body.viewpoint, 0);
    status(`${ans.steps} decisions (${ans.action_space} space), stopped at ${ans.stop_viewpoint}`);
    play();
  }
  // a results file: [{instr_id, trajectory: [[viewpoint, heading, elevation], ...]}], each hop one move
  function matchResult() {
    const sel = $("result");
    sel.innerHTML = "";
    const known = new Map(S.episodes.map((e) => [e.instr_id, e]));
    for (const r of S.results) {
      if (!known.has(String(r.instr_id))) continue;
      const o = document.createElement("option");
      o.value = String(r.instr_id);
      o.textContent = String(r.instr_id);
      sel.appendChild(o);
    }
  }
  async function loadResults(file) {
    const data = JSON.parse(await file.text());
    if (!Array.isArray(data)) throw new Error(`${file.name}: expected a list of {instr_id, trajectory}`);
    S.results = data.filter((r) => r && r.instr_id !== undefined && Array.isArray(r.trajectory));
    matchResult();
    const n = $("result").options.length;
    status(`${S.results.length} results read; ${n} in the chosen split` + (n ? "" : " (pick the split they are of)"), !n);
    if (n) await replayResult($("result").options[0].value);
  }
  async function replayResult(id) {
    const r = S.results.find((x) => String(x.instr_id) === id);
    await pickEpisode(id);
    const vps = r.trajectory.map((s) => (Array.isArray(s) ? s[0] : s));
    const tree = treeFromWalk(vps);
    S.source = "results";
    show(tree.nodes, tree.moves, vps[0], 0);
    play();
  }

  function wire() {
    $("token").value = sessionStorage.getItem("vlndist-token") || "";
    $("token").onchange = () => {
      if ($("token").value === S.token) return;  // a change event can fire again on blur: nothing new
      sessionStorage.setItem("vlndist-token", $("token").value);
      guarded(init);
    };
    $("split").onchange = () => guarded(() => loadSplit($("split").value));
    $("episode").onchange = () => guarded(() => pickEpisode($("episode").value));
    $("scan").onchange = () => guarded(async () => { S.episode = null; await loadScan($("scan").value); show([], [], null, 0); });
    $("run").onclick = () => guarded(run);
    $("play").onclick = play;
    $("first").onclick = () => { stop(); go(0); };
    $("prev").onclick = () => { stop(); go(S.step - 1); };
    $("next").onclick = () => { stop(); go(S.step + 1); };
    $("last").onclick = () => { stop(); go(S.moves.length); };
    $("slider").oninput = () => { stop(); go(parseInt($("slider").value, 10)); };
    $("results").onchange = () => guarded(() => loadResults($("results").files[0]));
    $("result").onchange = () => guarded(() => replayResult($("result").value));
  }
  async function init() {
    delete document.body.dataset.ready;
    S.token = $("token").value;
    try {
      const model = await api("v1/model");
      $("model").textContent = `${model.name} (${model.version}, ${model.fingerprint})`;
    } catch (e) { /* shown by the next call */ }
    const scans = await api("v1/scans");
    for (const [id, items] of [["scan", scans.scans.map((s) => [s.scan, `${s.scan} (${s.viewpoints} viewpoints` + (s.floors > 1 ? `, ${s.floors} floors)` : ")")])],
                               ["split", scans.splits.map((s) => [s, s])]]) {
      const sel = $(id);
      sel.innerHTML = "";
      for (const [v, text] of items) {
        const o = document.createElement("option");
        o.value = v; o.textContent = text; sel.appendChild(o);
      }
    }
    const split = scans.splits.includes("val_seen") ? "val_seen" : scans.splits[0];
    if (split) { $("split").value = split; await loadSplit(split); }
    else if (scans.scans.length) await loadScan(scans.scans[0].scan);
    document.body.dataset.ready = "1";
  }
  window.vlndistViewer = { state: S, go };
  wire();
  guarded(init);
})();
