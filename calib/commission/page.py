"""The commissioning page (plain HTML and a little JavaScript) and the downloadable report."""
from __future__ import annotations

import base64
import html
import json
import logging

log = logging.getLogger(__name__)

PAGE_HTML = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>sortcal commissioning</title>
<style>
 body { font-family: sans-serif; margin: 1em 2em; max-width: 1100px; }
 .box { border: 1px solid #ccc; border-radius: 6px; padding: .6em 1em; margin: .6em 0; }
 .done { background: #e6f6e6; } .err { color: #b00; white-space: pre-wrap; }
 label { display: inline-block; margin: .2em .6em .2em 0; } input { width: 7em; }
 img { max-width: 100%; } .row { display: flex; gap: 1em; flex-wrap: wrap; }
</style></head><body>
<h1>sortcal commissioning</h1>
<div id="advice" class="box">loading…</div>
<div id="progress" class="box" hidden></div>
<img id="belt" alt="belt diagram">
<div class="row"><img id="map" alt="grasp-error map"><img id="history" alt="worst bound"></div>
<div id="controller" class="box" hidden><button type="button" id="read_ctl">read from controller</button>
 fills the touch form with the robot's joints and TCP and the encoder (check it, then add the touch)</div>
<div class="row">
<form id="touch" class="box"><b>Touch</b><br>
 <label>target <input name="target"></label><label>encoder <input name="encoder"></label>
 <label>height mm <input name="height" value="0"></label><br>
 joints deg <label><input name="j1"></label><label><input name="j2"></label>
 <label><input name="j3"></label><br>
 or TCP mm <label><input name="x"></label><label><input name="y"></label><label><input name="z"></label><br>
 <button type="submit">add touch</button></form>
<form id="sight" class="box"><b>Sighting</b><br>
 <label>target <input name="target"></label><label>encoder <input name="encoder"></label>
 <label>height mm <input name="height" value="0"></label><br>
 pixel <label><input name="u"></label><label><input name="v"></label><br>
 or camera xyz mm <label><input name="cx"></label><label><input name="cy"></label>
 <label><input name="cz"></label><br>
 <button type="submit">add sighting</button></form>
</div>
<div id="error" class="err"></div>
<div id="downloads" class="box" hidden>
 <a id="dl_cal" href="#">calibration file</a> · <a id="dl_rep" href="#">report</a></div>
<p id="counts"></p>
<script>
const token = new URLSearchParams(location.search).get("token");
const q = (p) => token ? p + (p.includes("?") ? "&" : "?") + "token=" + encodeURIComponent(token) : p;
const hdr = token ? {"X-Sortcal-Token": token} : {};
let version = 0;
function num(v) {
  const t = v.trim(); if (t === "") return undefined;
  const n = Number(t); return isNaN(n) ? t : n;
}
function vec(f, names) {
  const vals = names.map(n => num(f.elements[n].value));
  if (vals.every(v => v === undefined)) return undefined;
  return vals.map(v => v === undefined ? null : v);
}
function show(s) {
  version += 1;
  const a = s.advice;
  const now = a.worst_u95_mm === null ? "not known yet (no fit)" : a.worst_u95_mm.toFixed(3) + " mm";
  let t = "<b>worst 95 % grasp-error bound:</b> <span id='worst'>" + now + "</span> (tolerance "
        + a.tolerance_mm + " mm)<br>";
  if (a.status === "done") {
    t += "<b id='status'>done</b>: the cell is within the tolerance.";
  } else {
    if (a.status === "cannot_reach") {
      t += "<b id='limit'>cannot reach the tolerance</b>: about " + a.reachable_u95_mm.toFixed(3)
        + " mm is what this cell can reach (see below). ";
    }
    t += "<b id='status'>next</b>: place target <b>" + s.next_target + "</b> at belt y <b>"
      + a.place.y_belt_mm.toFixed(0) + " mm</b> on the <b>" + a.place.height_mm.toFixed(0)
      + " mm</b> block, upstream of the camera; "
      + (a.sight_x_belt_mm ? "record a sighting (pixel and encoder) when it is at belt x <b id='sightx'>"
         + a.sight_x_belt_mm.map(x => x.toFixed(0)).join(", ") + "</b> mm (±20 mm), then " : "")
      + "touch it at belt x <b id='touchx'>"
      + a.touch_x_belt_mm.map(x => x.toFixed(0)).join(", ") + "</b> mm (±20 mm). Expected bound after: "
      + a.expected_worst_u95_mm.toFixed(3) + " mm.";
  }
  t += "<br><small>" + a.why + "</small>";
  const box = document.getElementById("advice");
  box.innerHTML = t; box.className = "box" + (a.status === "done" ? " done" : "");
  const p = document.getElementById("progress");
  if (s.in_progress) {
    p.hidden = false;
    const g = s.in_progress, mm = (xs) => xs.map(x => x.toFixed(0)).join(", ") + " mm";
    p.textContent = "in progress: target " + g.target
      + (g.sight_x_belt_mm.length ? ", still to sight at belt x " + mm(g.sight_x_belt_mm) : "")
      + ", still to touch at belt x " + mm(g.touch_x_belt_mm);
  } else { p.hidden = true; }
  const figs = [["belt", "/plot/belt.svg"], ["map", "/plot/map.png"], ["history", "/plot/history.svg"]];
  for (const [id, path] of figs)
    document.getElementById(id).src = q(path + "?v=" + s.observations + "." + version);
  document.getElementById("controller").hidden = !s.controller;
  document.getElementById("downloads").hidden = !s.fitted;
  document.getElementById("dl_cal").href = q("/download/calibration.json");
  document.getElementById("dl_rep").href = q("/download/report.html");
  document.getElementById("counts").textContent = s.observations + " observations: " + s.touches
    + " touches, " + s.sightings + " sightings, " + s.targets + " targets (" + s.session + ")";
}
async function refresh() { const r = await fetch(q("/api/state"), {headers: hdr}); show(await r.json()); }
async function post(kind, obs) {
  const err = document.getElementById("error");
  err.textContent = "saving…";
  const r = await fetch(q("/api/" + kind), {method: "POST", body: JSON.stringify(obs),
    headers: Object.assign({"Content-Type": "application/json"}, hdr)});
  const body = await r.json();
  if (!r.ok) { err.textContent = "not stored: " + body.error; return false; }
  err.textContent = ""; show(body); return true;
}
function common(f) {
  const o = {target: f.elements.target.value.trim(), encoder: num(f.elements.encoder.value),
             height: num(f.elements.height.value)};
  for (const k of Object.keys(o)) if (o[k] === undefined) delete o[k];
  return o;
}
document.getElementById("touch").addEventListener("submit", async (e) => {
  e.preventDefault(); const f = e.target; const o = common(f);
  const j = vec(f, ["j1", "j2", "j3"]), x = vec(f, ["x", "y", "z"]);
  if (j) o.joints_deg = j; if (x) o.tcp = x;
  if (await post("touch", o))
    for (const n of ["j1", "j2", "j3", "x", "y", "z", "encoder"]) f.elements[n].value = "";
});
document.getElementById("read_ctl").addEventListener("click", async () => {
  // the robot's joints and TCP and the encoder, from the controller: the form is filled, the
  // engineer checks it and adds the touch (validated like a typed one)
  const err = document.getElementById("error"); const f = document.getElementById("touch");
  err.textContent = "reading the controller…";
  const r = await fetch(q("/api/controller/reading"), {headers: hdr}); const body = await r.json();
  if (!r.ok) { err.textContent = "no reading: " + body.error; return; }
  const g = body.reading;
  ["j1", "j2", "j3"].forEach((n, i) => f.elements[n].value = g.joints_deg[i]);
  ["x", "y", "z"].forEach((n, i) => f.elements[n].value = g.tcp ? g.tcp[i] : "");
  f.elements.encoder.value = g.encoder; err.textContent = "";
});
document.getElementById("sight").addEventListener("submit", async (e) => {
  e.preventDefault(); const f = e.target; const o = common(f);
  const p = vec(f, ["u", "v"]), c = vec(f, ["cx", "cy", "cz"]);
  if (p) o.pixel = p; if (c) o.camera_xyz = c;
  if (await post("sight", o))
    for (const n of ["u", "v", "cx", "cy", "cz", "encoder"]) f.elements[n].value = "";
});
refresh();
</script></body></html>
"""


def report_html(state, plots) -> str:
    """A self-contained HTML report: the advice, the numbers, the figures inline."""
    from calib.commission.design import Layout
    adv = state.advice
    doc = adv.document()
    fit = adv.basis.fit
    png = base64.b64encode(plots.error_maps(adv)).decode()
    belt = plots.belt_diagram(adv, Layout.from_session(state.session)).decode()
    hist = plots.bound_history(state.meta.get("history", []), state.tolerance_mm).decode()
    residuals = json.dumps(getattr(fit, "residuals", {}) or {}, indent=1, default=float)
    return (f"<!doctype html><html><head><meta charset='utf-8'><title>sortcal commissioning "
            f"report</title></head><body><h1>Commissioning report</h1>"
            f"<p>session <code>{html.escape(str(state.path))}</code>: "
            f"{len(state.session.touches)} touches, {len(state.session.target_ids)} targets.</p>"
            f"<p>status <b>{doc['status']}</b>; worst 95 % grasp-error bound "
            f"{doc['worst_u95_mm']} mm (tolerance {doc['tolerance_mm']} mm).</p>"
            f"<pre>{html.escape(json.dumps(doc, indent=1))}</pre>{belt}"
            f"<img src='data:image/png;base64,{png}'>{hist}"
            f"<h2>Residuals of the fit</h2><pre>{html.escape(residuals)}</pre></body></html>")
