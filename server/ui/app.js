// dmil-server's operator page (docs/status-page.md). It polls GET /ui/live with fetch() twice a second and shows
// every robot; each button calls the server's existing API with the operator's token, which is kept in this tab's
// sessionStorage and sent only as the Authorization header (never in a URL). Everything that comes from the server
// (robot ids, model names, reports, error details) goes into the page as text: the DOM is built with
// createElement and textContent, never from markup.
"use strict";

(() => {
  const POLL_MS = 500;
  const STRIP = 400; // the acts the skill strip shows (server/live.py, STRIP)
  const TOKEN_KEY = "dmil-operator-token";
  const PALETTE = ["#4e79a7", "#f28e2b", "#e15759", "#76b7b2", "#59a14f",
                   "#edc948", "#b07aa1", "#ff9da7", "#9c755f", "#17becf"];
  const HOLD = "#c9c9c9"; // skill -1: the hold action (stopped)
  const cards = new Map(); // robot id -> its card's elements
  let server = null;
  let modelsKey = "";
  let pollsSent = 0; // each poll's number, in the order sent
  let pollShown = 0; // the newest poll whose reply is on the page: an older reply coming later is stale

  // ------------------------------------------------------------------ building the DOM, as text only
  function el(tag, props, ...children) {
    const node = document.createElement(tag);
    for (const [key, value] of Object.entries(props || {})) {
      if (key === "innerHTML" || key === "outerHTML") throw new Error("markup is never set from data");
      if (key === "class") node.className = value;
      else if (key === "text") node.textContent = value;
      else if (key === "role" || key.startsWith("data-") || key.startsWith("aria-")) node.setAttribute(key, String(value));
      else node[key] = value;
    }
    for (const child of children) {
      if (child === null || child === undefined) continue;
      node.append(child instanceof Node ? child : document.createTextNode(String(child)));
    }
    return node;
  }

  const $ = (id) => document.getElementById(id);
  const text = (value, fallback = "—") => (value === null || value === undefined || value === "" ? fallback : String(value));
  const num = (value, digits = 3) => (typeof value === "number" && Number.isFinite(value) ? value.toPrecision(digits) : text(value));

  function ago(seconds) {
    if (typeof seconds !== "number" || !Number.isFinite(seconds)) return "—";
    if (seconds < 1) return "just now";
    if (seconds < 90) return `${Math.round(seconds)} s ago`;
    if (seconds < 5400) return `${Math.round(seconds / 60)} min ago`;
    return `${(seconds / 3600).toFixed(1)} h ago`;
  }

  function when(unixSeconds) {
    if (typeof unixSeconds !== "number") return "—";
    return new Date(unixSeconds * 1000).toLocaleString([], { month: "short", day: "numeric", hour: "2-digit",
                                                             minute: "2-digit" });
  }

  // ------------------------------------------------------------------ the token and the API
  const token = () => sessionStorage.getItem(TOKEN_KEY) || "";

  function headers(extra) {
    const out = Object.assign({}, extra || {});
    const t = token();
    if (t) out.Authorization = `Bearer ${t}`;
    return out;
  }

  // One call of the server's API; resolves to {ok, status, data} or {ok: false, status, error, detail}.
  async function call(method, path, body) {
    const form = body instanceof FormData;
    const init = { method, cache: "no-store", headers: headers(body === undefined || form ? {} : { "Content-Type": "application/json" }) };
    if (body !== undefined) init.body = form ? body : JSON.stringify(body);
    let response;
    try {
      response = await fetch(path, init);
    } catch (err) {
      return { ok: false, status: 0, error: "unreachable", detail: `the server did not answer (${err})` };
    }
    let data = null;
    try {
      data = await response.json();
    } catch (err) {
      data = null;
    }
    if (response.ok && (data === null || typeof data !== "object")) { // a proxy's page, say: not the server's answer
      return { ok: false, status: response.status, error: "not_json", detail: "the reply is not a JSON object" };
    }
    if (!response.ok) {
      return {
        ok: false, status: response.status,
        error: (data && data.error) || `http_${response.status}`,
        detail: (data && data.detail) || response.statusText,
      };
    }
    return { ok: true, status: response.status, data };
  }

  function refusal(label, result) {
    let why = `${label} refused: ${result.status} ${result.error}: ${result.detail}`;
    if ((result.status === 401 || result.status === 403) && !token()) why += " (no token entered in this tab)";
    return why;
  }

  function show(node, message, ok) {
    node.textContent = message;
    node.dataset.outcome = ok ? "ok" : "refused";
  }

  const robotPath = (id) => `/robots/${encodeURIComponent(id)}`;

  async function action(card, label, method, path, body) {
    show(card.message, `${label}…`, true);
    const result = await call(method, path, body);
    if (result.ok) {
      const r = result.data || {};
      if (r.deleted) show($("notice"), `deleted robot ${r.deleted}`, true);
      else show(card.message, `${label}: done (state ${text(r.state)}, version ${text(r.version)})`, true);
      poll(false);
    } else {
      show(card.message, refusal(label, result), false);
    }
  }

  // A recorded episode, fetched with the operator's token (a plain link cannot send it) and saved from a blob.
  async function download(card, path, filename) {
    show(card.message, `downloading ${filename}…`, true);
    let response;
    try {
      response = await fetch(path, { cache: "no-store", headers: headers() });
    } catch (err) {
      return show(card.message, `download refused: the server did not answer (${err})`, false);
    }
    if (!response.ok) {
      let data = {};
      try { data = await response.json(); } catch (err) { data = {}; }
      return show(card.message, refusal("download", { status: response.status, error: data.error || "", detail: data.detail || "" }), false);
    }
    const link = el("a", { href: URL.createObjectURL(await response.blob()), download: filename });
    document.body.append(link);
    link.click();
    link.remove();
    show(card.message, `downloaded ${filename}`, true);
  }

  // ------------------------------------------------------------------ the token box
  function showTokenState() {
    const state = $("token-state");
    if (token()) state.textContent = "token set for this tab";
    else if (server && !server.token_required) state.textContent = "this server runs without a token (--insecure)";
    else state.textContent = "no token: actions will be refused";
    state.dataset.set = token() ? "yes" : "no";
  }

  function useToken() {
    const input = $("token");
    if (input.value.trim()) sessionStorage.setItem(TOKEN_KEY, input.value.trim());
    input.value = "";
    showTokenState();
    poll(false);
  }

  // ------------------------------------------------------------------ a robot's card
  function fact(label) {
    const value = el("dd");
    return [el("dt", { text: label }), value];
  }

  function makeCard(id) {
    const c = { id, historyKey: null, legendKey: null };
    const facts = el("dl", { class: "facts" });
    for (const [key, label] of [["model", "model"], ["embodiment", "embodiment"], ["version", "serving"], ["backend", "backend"]]) {
      const [dt, dd] = fact(label);
      c[key] = dd;
      facts.append(dt, dd);
    }
    const figures = el("dl", { class: "figures" });
    for (const [key, label] of [["rate", "act rate"], ["p50", "compute p50"], ["p99", "compute p99"],
                                ["dropped", "dropped (stale)"], ["lastAct", "last act"]]) {
      const [dt, dd] = fact(label);
      c[key] = dd;
      figures.append(el("div", { class: "figure" }, dt, dd));
    }
    c.title = el("h2", { text: id });
    c.state = el("span", { class: "state" });
    c.reason = el("p", { class: "reason" });
    c.errors = el("tbody");
    c.errorsBox = el("div", { class: "errors" },
      el("h3", { text: "Errors" }),
      el("table", {}, el("thead", {}, el("tr", {}, ...["code", "count", "where", "last", "detail"].map((h) => el("th", { text: h })))), c.errors));
    c.canvas = el("canvas", { class: "strip", width: 2 * STRIP, height: 28, "data-count": 0,
                              title: "the skill of each of the last acts, newest on the right; a black line: a new version starts" });
    c.legend = el("div", { class: "legend" });
    c.caption = el("p", { class: "caption" });
    c.history = el("tbody");
    c.message = el("p", { class: "message", role: "status" });
    c.recordState = el("span", { class: "record-state" });
    c.record = el("button", { type: "button", class: "record" });
    c.record.addEventListener("click", () => action(c, c.recordOn ? "stop recording" : "record", "POST",
      `${robotPath(id)}/record`, { on: !c.recordOn }));
    c.episodes = el("ul", { class: "episodes" });

    c.stop = el("button", { type: "button", text: "Stop", class: "stop" });
    c.resume = el("button", { type: "button", text: "Resume", class: "resume" });
    c.adapt = el("button", { type: "button", text: "Adapt from a file…", class: "adapt" });
    c.del = el("button", { type: "button", text: "Delete…", class: "delete" });
    c.confirmDel = el("button", { type: "button", text: `Delete ${id} and its versions`, class: "confirm-delete danger" });
    c.cancelDel = el("button", { type: "button", text: "Cancel", class: "cancel-delete" });
    c.confirmBox = el("span", { class: "confirm", hidden: true }, c.confirmDel, c.cancelDel);
    c.stop.addEventListener("click", () => action(c, "stop", "POST", `${robotPath(id)}/stop`));
    c.resume.addEventListener("click", () => action(c, "resume", "POST", `${robotPath(id)}/resume`));
    c.del.addEventListener("click", () => { c.confirmBox.hidden = false; });
    c.cancelDel.addEventListener("click", () => { c.confirmBox.hidden = true; });
    c.confirmDel.addEventListener("click", () => {
      c.confirmBox.hidden = true;
      action(c, "delete", "DELETE", robotPath(id));
    });
    c.adapt.addEventListener("click", () => {
      $("adapt-robot").value = id;
      $("adapt").scrollIntoView({ behavior: "smooth", block: "start" });
      $("adapt-file").focus();
    });

    c.root = el("article", { class: "robot", "data-robot": id },
      el("header", {}, c.title, c.state),
      c.reason,
      facts,
      figures,
      el("div", { class: "strip-box" }, el("h3", { text: "Sub-skills, act by act" }), c.canvas, c.legend, c.caption),
      c.errorsBox,
      el("div", { class: "recording" }, el("h3", { text: "Recorded episodes" }), c.recordState, c.record, c.episodes),
      el("div", { class: "actions" }, c.stop, c.resume, c.adapt, c.del, c.confirmBox),
      c.message,
      el("details", { class: "history", open: true }, el("summary", { text: "Versions and their adaptation reports" }),
        el("div", { class: "scroll" }, el("table", {}, el("thead", {}, el("tr", {}, ...["version", "installed",
          "demonstrations", "high-level loss", "sub-skill loss", "wall time", "outside training range", "schedule", ""]
          .map((h) => el("th", { text: h })))), c.history))));
    return c;
  }

  function drawStrip(c, live, numSkills) {
    const ctx = c.canvas.getContext("2d");
    const w = c.canvas.width;
    const h = c.canvas.height;
    const cell = w / STRIP;
    const skills = Array.isArray(live.skills) ? live.skills.slice(-STRIP) : [];
    const offset = STRIP - skills.length; // newest on the right
    ctx.fillStyle = "#f3f3f3";
    ctx.fillRect(0, 0, w, h);
    let i = 0;
    while (i < skills.length) { // one rectangle per run of the same skill
      let j = i;
      while (j < skills.length && skills[j] === skills[i]) j++;
      const s = Number(skills[i]);
      ctx.fillStyle = s < 0 || !Number.isInteger(s) ? HOLD : PALETTE[s % PALETTE.length];
      ctx.fillRect((offset + i) * cell, 0, (j - i) * cell, h);
      i = j;
    }
    ctx.fillStyle = "#000";
    for (const [start] of Array.isArray(live.versions) ? live.versions : []) {
      if (start > 0) ctx.fillRect((offset + start) * cell - 1, 0, 2, h);
    }
    c.canvas.dataset.count = String(skills.length);
    let switches = 0;
    for (let k = 1; k < skills.length; k++) if (skills[k] !== skills[k - 1]) switches++;
    const now = skills.length ? skills[skills.length - 1] : null;
    c.canvas.dataset.switches = String(switches);
    c.caption.textContent = skills.length
      ? `last ${skills.length} acts · now ${now < 0 ? "holding (stopped)" : `skill ${now}`} · ${switches} switches`
      : "no act yet";
    const key = String(numSkills);
    if (key !== c.legendKey) {
      c.legendKey = key;
      const chips = [];
      for (let s = 0; s < (Number.isInteger(numSkills) ? numSkills : 0); s++) {
        chips.push(el("span", { class: "chip", "data-skill": s }, el("span", { class: `swatch skill-${s % PALETTE.length}` }), `skill ${s}`));
      }
      chips.push(el("span", { class: "chip" }, el("span", { class: "swatch hold" }), "hold"));
      c.legend.replaceChildren(...chips);
    }
  }

  function reportCells(entry) {
    const r = entry.report || {};
    const demos = `${text(r.demos)} demo${r.demos === 1 ? "" : "s"}, ${text(r.demo_steps)} steps`;
    const outside = Array.isArray(r.outside_training_range) && r.outside_training_range.length
      ? r.outside_training_range.join(", ") : "none";
    const schedule = `${text(r.steps)} steps, lr ${text(r.lr)}`
      + (r.levels && r.levels !== "variant" ? `, levels ${r.levels}` : "")
      + (r.clipped_actions ? `, ${r.clipped_actions} actions clipped` : "");
    return [
      when(entry.created), demos,
      `${num(r.high_loss_before)} → ${num(r.high_loss_after)}`,
      `${num(r.low_loss_before)} → ${num(r.low_loss_after)}`,
      typeof r.wall_time_s === "number" ? `${r.wall_time_s.toFixed(2)} s` : "—",
      outside, schedule,
    ];
  }

  const NOWRAP = [false, false, true, true, true, false, false]; // the losses and the wall time stay on one line

  function drawHistory(c, robot) {
    const history = Array.isArray(robot.history) ? robot.history : [];
    const key = JSON.stringify([history.map((h) => h.version), robot.version, robot.state === "failed"]);
    if (key === c.historyKey) return;
    c.historyKey = key;
    const rows = [];
    const entries = [...history].sort((a, b) => b.version - a.version);
    entries.push({ version: 0, base: true });
    for (const entry of entries) {
      const current = entry.version === robot.version;
      const button = el("button", { type: "button", class: "rollback", "data-version": entry.version,
                                    text: current ? "serving" : "Roll back",
                                    title: current ? "the version this robot is served" : `serve v${entry.version} again`,
                                    disabled: current || robot.state === "failed" });
      button.addEventListener("click", () => action(c, `rollback to v${entry.version}`, "POST",
        `${robotPath(c.id)}/rollback`, { version: entry.version }));
      const cells = entry.base ? [el("td", { colSpan: 7, class: "base", text: "the model's meta-trained hierarchy" })]
        : reportCells(entry).map((v, i) => el("td", { text: v, class: NOWRAP[i] ? "nowrap" : "wrap" }));
      rows.push(el("tr", { class: current ? "current" : "", "data-version": entry.version },
        el("td", { text: `v${entry.version}` }), ...cells, el("td", {}, button)));
    }
    c.history.replaceChildren(...rows);
  }

  function drawErrors(c, live) {
    const errors = Object.entries(live.errors || {}).sort((a, b) => (b[1].last || 0) - (a[1].last || 0));
    c.errorsBox.dataset.count = String(errors.length);
    c.errors.replaceChildren(...errors.map(([code, e]) => el("tr", { "data-code": code },
      el("td", { text: code }), el("td", { text: text(e.count) }), el("td", { text: text(e.where) }),
      el("td", { text: ago(live.now - e.last) }), el("td", { class: "detail", text: text(e.detail) }))));
    if (!errors.length) c.errors.replaceChildren(el("tr", {}, el("td", { colSpan: 5, class: "none", text: "none" })));
  }

  function drawRecording(c, robot) {
    const rec = robot.recording || {};
    c.recordOn = rec.recording === true;
    c.record.textContent = c.recordOn ? "Stop recording" : "Record";
    c.record.disabled = robot.state === "failed";
    c.recordState.textContent = rec.fault ? `recording stopped: ${rec.fault}` : (c.recordOn ? "recording" : "not recording");
    c.recordState.dataset.fault = rec.fault ? "yes" : "no";
    const episodes = Array.isArray(rec.episodes) ? [...rec.episodes].reverse() : [];
    const key = JSON.stringify(episodes.map((e) => e.episode));
    if (key === c.episodesKey) return;
    c.episodesKey = key;
    c.episodes.replaceChildren(...episodes.map((e) => {
      const path = `${robotPath(c.id)}/episodes/${encodeURIComponent(e.episode)}`;
      const mcap = el("button", { type: "button", class: "episode-mcap", text: "MCAP", title: "for Foxglove, dmil plot --episode" });
      const lerobot = el("button", { type: "button", class: "episode-lerobot", text: "LeRobot", title: "a dataset for dmil import lerobot" });
      mcap.addEventListener("click", () => download(c, `${path}?format=mcap`, `${c.id}-${e.episode}.mcap`));
      lerobot.addEventListener("click", () => download(c, `${path}?format=lerobot`, `${c.id}-${e.episode}.tar`));
      return el("li", { "data-episode": e.episode },
        el("span", { text: `${when(e.started)} · ${text(e.frames)} acts · v${text(e.version)} · closed by ${text(e.closed_by)}` }),
        mcap, lerobot);
    }));
    if (!episodes.length) c.episodes.replaceChildren(el("li", { class: "none", text: "none" }));
  }

  function updateCard(c, robot) {
    const live = robot.live || {};
    const state = text(robot.state, "unknown");
    c.root.dataset.state = state;
    c.state.textContent = state === "failed" ? "set aside (failed)" : state;
    c.reason.textContent = robot.reason ? `why: ${robot.reason}` : "";
    c.reason.hidden = !robot.reason;
    c.model.textContent = robot.bundle ? `${text(robot.model)} (bundle ${shortHash(robot.bundle)})` : text(robot.model);
    c.embodiment.textContent = text(robot.embodiment);
    c.version.textContent = robot.version === null || robot.version === undefined ? "—"
      : `v${robot.version}${robot.version === 0 ? " (base)" : ""}`;
    c.backend.textContent = text(robot.backend);
    c.rate.textContent = typeof live.rate_hz === "number" ? `${live.rate_hz.toFixed(1)} Hz` : "—";
    const compute = live.compute_us || {};
    c.p50.textContent = typeof compute.p50 === "number" ? `${compute.p50.toFixed(0)} µs` : "—";
    c.p99.textContent = typeof compute.p99 === "number" ? `${compute.p99.toFixed(0)} µs` : "—";
    c.dropped.textContent = `${text(live.dropped, "0")}${live.last_drop ? ` (last ${ago(live.now - live.last_drop)})` : ""}`;
    c.lastAct.textContent = typeof live.last_act_s_ago === "number" ? ago(live.last_act_s_ago) : "none yet";
    const failed = state === "failed";
    c.stop.disabled = failed || robot.stopped === true;
    c.resume.disabled = failed || robot.stopped !== true;
    c.adapt.disabled = failed;
    drawStrip(c, live, robot.num_skills);
    drawErrors(c, live);
    drawRecording(c, robot);
    drawHistory(c, robot);
  }

  // ------------------------------------------------------------------ the whole page
  // a bundle's content hash as the repository index gives it, cut to 12 digits (the full one is in the title)
  function shortHash(hash) {
    return typeof hash === "string" ? hash.slice(0, 12) : "?";
  }

  function drawServer(info) {
    const models = Array.isArray(info.models) ? info.models : [];
    $("server-facts").textContent = `server ${text(info.server_id)} · reads ${text(info.reads)} · `
      + `models: ${models.map((m) => `${text(m.name)} (${text(m.embodiment)}, bundle ${shortHash(m.bundle)})`)
        .join(", ") || "none"}`;
    $("server-facts").title = models.map((m) => `${text(m.name)}: bundle ${text(m.bundle)}`).join("\n");
    const key = JSON.stringify(models.map((m) => m.name));
    if (key !== modelsKey) {
      modelsKey = key;
      const select = $("adapt-model");
      select.replaceChildren(el("option", { value: "", text: "the robot's own (or the only one)" }),
        ...models.map((m) => el("option", { value: String(m.name), text: text(m.name) })));
    }
  }

  function render(data) {
    server = data.server || {};
    drawServer(server);
    showTokenState();
    const list = $("robots");
    const robots = Array.isArray(data.robots) ? data.robots : [];
    const seen = new Set();
    for (const robot of robots) {
      const id = String(robot.robot_id);
      seen.add(id);
      let c = cards.get(id);
      if (!c) {
        c = makeCard(id);
        cards.set(id, c);
      }
      updateCard(c, robot);
    }
    for (const [id, c] of cards) {
      if (!seen.has(id)) {
        c.root.remove();
        cards.delete(id);
      }
    }
    const order = [...cards.keys()].sort();
    const shown = [...list.children].map((n) => n.dataset.robot);
    if (order.length === 0) {
      if (!(list.firstElementChild && list.firstElementChild.id === "empty")) {
        list.replaceChildren(el("p", { id: "empty", text: "No robot is registered yet. A robot registers with "
          + "PUT /robots/{id} or its first POST /adapt (the form above)." }));
      }
    } else if (JSON.stringify(order) !== JSON.stringify(shown)) {
      list.replaceChildren(...order.map((id) => cards.get(id).root));
    }
    const ids = $("robot-ids");
    if (ids.children.length !== order.length || [...ids.children].some((o, i) => o.value !== order[i])) {
      ids.replaceChildren(...order.map((id) => el("option", { value: id })));
    }
    $("updated").textContent = `updated ${new Date().toLocaleTimeString()}`;
  }

  function banner(message) {
    const node = $("banner");
    node.hidden = !message;
    node.textContent = message || "";
  }

  function showFeed(result) {
    if (result.ok) {
      banner(null);
      render(result.data);
    } else if (result.status === 401 || result.status === 403) {
      banner(`This server needs the operator token to show its robots (--reads robots): ${result.status} `
        + `${result.error}: ${result.detail}`);
      showTokenState();
    } else {
      banner(`Cannot read the robots: ${result.status} ${result.error}: ${result.detail}`);
    }
  }

  // One read of the feed. Polls overlap (an action polls at once, beside the loop): a reply older than the one on
  // the page is dropped. Whatever a reply holds, the loop goes on: one reply that cannot be shown must not stop
  // the page for good.
  async function poll(reschedule = true) {
    const number = ++pollsSent;
    try {
      const result = await call("GET", "/ui/live");
      if (number < pollShown) return;
      pollShown = number;
      showFeed(result);
    } catch (err) {
      banner(`Cannot show the robots: ${err}`);
    } finally {
      if (reschedule) setTimeout(poll, POLL_MS);
    }
  }

  async function adaptFromFile() {
    const out = $("adapt-result");
    const robotId = $("adapt-robot").value.trim();
    const file = $("adapt-file").files[0];
    if (!robotId) return show(out, "adapt: name the robot (its id)", false);
    if (!file) return show(out, "adapt: choose a demonstration file (.npz, .hdf5 or .parquet)", false);
    const form = new FormData();
    form.append("robot_id", robotId);
    if ($("adapt-model").value) form.append("model", $("adapt-model").value);
    if ($("adapt-settings").value.trim()) form.append("settings", $("adapt-settings").value.trim());
    form.append("file", file, file.name);
    const button = $("adapt-go");
    button.disabled = true;
    show(out, `adapting ${robotId} from ${file.name}…`, true);
    const result = await call("POST", "/adapt", form);
    button.disabled = false;
    if (result.ok) {
      const r = result.data;
      const report = r.report || {};
      show(out, `adapted ${r.robot_id} (${r.model}): now serving v${r.version}, from ${text(report.demos)} `
        + `demonstration(s) of ${text(report.demo_steps)} steps in ${num(report.wall_time_s)} s`, true);
      poll(false);
    } else {
      show(out, refusal("adapt", result), false);
    }
  }

  function start() {
    $("token-use").addEventListener("click", useToken);
    $("token").addEventListener("keydown", (event) => { if (event.key === "Enter") useToken(); });
    $("token-forget").addEventListener("click", () => {
      sessionStorage.removeItem(TOKEN_KEY);
      showTokenState();
      poll(false);
    });
    $("adapt-go").addEventListener("click", adaptFromFile);
    showTokenState();
    poll();
  }

  window.dmilPage = { render, el }; // for tests: render crafted data (tests/test_status_page.py)
  if (document.readyState === "loading") document.addEventListener("DOMContentLoaded", start);
  else start();
})();
