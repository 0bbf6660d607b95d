"""`tsma map report`: one self-contained HTML page of a track, for a maintenance engineer.

No network and no library: the data are embedded as JSON and drawn by a few lines of script into
SVG when the page opens: the map as it is now (the latest joint solution, or the passes of the
latest window fused) with its sigma band, its history faint behind it (the earlier solutions, or
the all-time fusion and every pass: an all-time line of six passes hid a new 35 % loss), the rail's
unloaded level beside it where a joint solution gives one, a chainage x time picture of each
pass's change against the map, and the alerts as a table. Axis ticks sit at round values.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

import numpy as np

from . import passdata, service
from .store import MapStore

QUALITY_PASSES = 10  # the latest passes whose graded level the page lists

_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>tsma_ros track map: __TITLE__</title>
<style>
body { font-family: sans-serif; margin: 1.5em; color: #222; }
h1 { font-size: 1.3em; } h2 { font-size: 1.05em; margin-top: 1.5em; }
table { border-collapse: collapse; font-size: 0.9em; } td, th { border: 1px solid #bbb; padding: 2px 8px; }
svg { border: 1px solid #ddd; background: #fff; }
.note { color: #666; font-size: 0.85em; }
</style></head><body>
<h1>Track __TITLE__</h1>
<p class="note">__SUMMARY__</p>
<h2>Stiffness along the track now (MN/m): __NOW__, &plusmn;1&sigma; band; its history faint behind it</h2>
<svg id="profile" width="1000" height="320"></svg>
<h2>The rail's unloaded level (mm, positive down), &plusmn;1&sigma;</h2>
<svg id="level" width="1000" height="200"></svg>
<p class="note" id="level-note"></p>
<h2>__CHANGE_TITLE__ (chainage &times; time)</h2>
<svg id="change" width="1000" height="__CH__"></svg>
<p class="note">Blue: stiffer than the map, red: softer (&plusmn;30 % at full colour).</p>
<h2>Track geometry: the longitudinal level graded per segment (EN 13848-5 and -6 measures)</h2>
<table id="quality"><tr><th>from</th><th>segment (m)</th><th>band</th><th>covered (m)</th><th>std (mm)</th>
<th>largest isolated defect (mm)</th><th>at (m)</th><th>note</th></tr></table>
<p class="note">The map's row is its unloaded level, solved over every pass (its measures' &sigma; are not
computed); each pass's is its loaded level, solved along its run, &plusmn;1&sigma;.</p>
<h2>Alerts</h2>
<table id="alerts"><tr><th>kind</th><th>worst at (m)</th><th>from (m)</th><th>to (m)</th><th>change</th><th>z</th>
<th>first seen (UTC)</th><th>last seen (UTC)</th></tr></table>
<script id="data" type="application/json">__DATA__</script>
<script>
const D = JSON.parse(document.getElementById("data").textContent);
const NS = "http://www.w3.org/2000/svg";
function el(parent, name, attrs) {
  const e = document.createElementNS(NS, name);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  parent.appendChild(e); return e;
}
function path(xs, ys, sx, sy) {
  let d = "", pen = false;
  for (let i = 0; i < xs.length; i++) {
    if (ys[i] === null) { pen = false; continue; }
    d += (pen ? "L" : "M") + sx(xs[i]).toFixed(1) + "," + sy(ys[i]).toFixed(1); pen = true;
  }
  return d;
}
function niceStep(span, n) {
  const raw = span / n, p = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [1, 2, 5, 10]) if (m * p >= raw) return m * p;
  return 10 * p;
}
function ticks(lo, hi, n) {
  const st = niceStep(hi - lo, n), out = [];
  for (let v = Math.ceil(lo / st) * st; v <= hi + 1e-9 * st; v += st) out.push(Math.round(v / st) * st);
  return {values: out, step: st};
}
function axes(svg, xs, ys, sx, sy, H, unit) {
  const ty = ticks(ys[0], ys[1], 5), tx = ticks(xs[0], xs[1], 8);
  const dy = ty.step < 1 ? Math.max(0, -Math.floor(Math.log10(ty.step))) : 0;
  for (const y of ty.values) {
    el(svg, "line", {x1: 55, x2: 60, y1: sy(y), y2: sy(y), stroke: "#555", class: "tick"});
    el(svg, "text", {x: 5, y: sy(y) + 4, "font-size": 11}).textContent = y.toFixed(dy);
  }
  for (const x of tx.values) {
    el(svg, "line", {x1: sx(x), x2: sx(x), y1: H - 30, y2: H - 25, stroke: "#555", class: "tick"});
    el(svg, "text", {x: sx(x) - 15, y: H - 8, "font-size": 11}).textContent = x.toFixed(0) + (unit || "");
  }
}
const W = 1000, H = 320, L = 60, R = 10, T = 10, B = 30;
const c = D.fused.chainage, lo = D.fused.lo, hi = D.fused.hi, k = D.fused.k;
const all = k.concat(lo, hi).filter(v => v !== null);
const ymin = Math.min(...all) * 0.95, ymax = Math.max(...all) * 1.05;
const sx = x => L + (x - c[0]) / (c[c.length - 1] - c[0]) * (W - L - R);
const sy = y => T + (ymax - y) / (ymax - ymin) * (H - T - B);
const svg = document.getElementById("profile");
for (const h of D.history) el(svg, "path", {d: path(h.c, h.k, sx, sy), fill: "none", stroke: "#2c6fbb",
                                            "stroke-opacity": 0.45, "stroke-width": 1.0, class: "history"});
let band = "";
for (let i = 0; i < c.length; i++) if (hi[i] !== null) band += (band ? "L" : "M") + sx(c[i]) + "," + sy(hi[i]);
for (let i = c.length - 1; i >= 0; i--) if (lo[i] !== null) band += "L" + sx(c[i]) + "," + sy(lo[i]);
el(svg, "path", {d: band + "Z", fill: "#f4a460", "fill-opacity": 0.35, stroke: "none", class: "band"});
for (const p of D.passes) el(svg, "path", {d: path(p.c, p.k, sx, sy), fill: "none", stroke: "#888",
                                           "stroke-opacity": 0.35, "stroke-width": 0.8, class: "pass"});
el(svg, "path", {d: path(c, k, sx, sy), fill: "none", stroke: "#c0392b", "stroke-width": 1.6, class: "fused"});
axes(svg, [c[0], c[c.length - 1]], [ymin, ymax], sx, sy, H, " m");
const lv = document.getElementById("level");
if (D.level) {
  const g = D.level, H2 = 200;
  const vals = g.lo.concat(g.hi);
  const l0 = Math.min(...vals), l1 = Math.max(...vals), pad = 0.05 * (l1 - l0 + 1e-9);
  const gy = y => T + (l1 + pad - y) / (l1 - l0 + 2 * pad) * (H2 - T - B);
  let gb = "";
  for (let i = 0; i < g.c.length; i++) gb += (gb ? "L" : "M") + sx(g.c[i]) + "," + gy(g.hi[i]);
  for (let i = g.c.length - 1; i >= 0; i--) gb += "L" + sx(g.c[i]) + "," + gy(g.lo[i]);
  el(lv, "path", {d: gb + "Z", fill: "#9bc", "fill-opacity": 0.4, stroke: "none"});
  el(lv, "path", {d: path(g.c, g.level, sx, gy), fill: "none", stroke: "#246", "stroke-width": 1.2, class: "level"});
  axes(lv, [c[0], c[c.length - 1]], [l0 - pad, l1 + pad], sx, gy, H2, " m");
} else {
  document.getElementById("level-note").textContent = "No joint solution yet (tsma map solve): the level is not known.";
}
const ch = document.getElementById("change"), rowH = 14;
D.changes.forEach((p, j) => {
  el(ch, "text", {x: 2, y: j * rowH + 11, "font-size": 10}).textContent = p.start.slice(0, 10);
  for (let i = 0; i < p.c.length; i++) {
    if (p.rel[i] === null) continue;
    const v = Math.max(-1, Math.min(1, p.rel[i] / 0.3));
    const col = v < 0 ? `rgb(255,${Math.round(255 * (1 + v))},${Math.round(255 * (1 + v))})`
                      : `rgb(${Math.round(255 * (1 - v))},${Math.round(255 * (1 - v))},255)`;
    el(ch, "rect", {x: sx(p.c[i]), y: j * rowH, width: Math.max(1, sx(p.c[i] + D.spacing) - sx(p.c[i])),
                    height: rowH - 1, fill: col, class: "cell"});
  }
});
const qt = document.getElementById("quality");
function mm(v, sd) {
  return v === null ? "" : (1e3 * v).toFixed(2) + (sd === null ? "" : " \u00b1 " + (1e3 * sd).toFixed(2));
}
for (const q of D.quality) {
  const tr = document.createElement("tr");
  for (const v of [q.from, q.segment_start_m.toFixed(0) + "-" + q.segment_end_m.toFixed(0), q.band,
                   q.covered_m.toFixed(0), mm(q.std_m, q.std_sd_m), mm(q.peak_m, q.peak_sd_m),
                   q.peak_at_m === null ? "" : q.peak_at_m.toFixed(2), q.note]) {
    const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
  }
  qt.appendChild(tr);
}
const tab = document.getElementById("alerts");
for (const a of D.alerts) {
  const tr = document.createElement("tr");
  for (const v of [a.kind, a.chainage_m.toFixed(3), a.start_m.toFixed(3), a.end_m.toFixed(3),
                   (100 * a.change_fraction).toFixed(0) + " %", a.z === null ? "" : a.z.toFixed(1),
                   a.first_seen_utc, a.last_seen_utc]) {
    const td = document.createElement("td"); td.textContent = v; tr.appendChild(td);
  }
  tab.appendChild(tr);
}
document.body.setAttribute("data-drawn", String(document.querySelectorAll("path.fused").length));
</script></body></html>
"""


def _list(a: np.ndarray, scale: float = 1.0) -> list:
    return [None if not np.isfinite(v) else round(float(v) * scale, 4) for v in a]


def write(store: MapStore, track_id: str, spacing: float, path: str | Path) -> Path:
    import datetime as dt

    sols = store.solutions(track_id)
    history: list[dict] = []
    level = None
    if sols:
        f = service.solution_profile(store, sols[-1])
        latest = json.loads(sols[-1]["summary"])
        if latest.get("update"):
            now = (f"the belief of {latest['belief_passes']} passes, updated by {sols[-1]['passes']} on "
                   f"{sols[-1]['last_pass_utc'][:10]}")
        else:
            now = (f"the joint solution of {sols[-1]['passes']} passes, {sols[-1]['first_pass_utc'][:10]} to "
                   f"{sols[-1]['last_pass_utc'][:10]}")
        for s_ in sols[:-1]:
            h = service.solution_profile(store, s_)
            history.append({"c": _list(h.chainage), "k": _list(h.stiffness, 1e-6)})
        g = store.solution_geometry(int(sols[-1]["id"]))
        if g.shape[0]:
            level = {"c": _list(g[:, 0]), "level": _list(g[:, 1], 1e3), "lo": _list(g[:, 1] - g[:, 2], 1e3),
                     "hi": _list(g[:, 1] + g[:, 2], 1e3)}
    else:
        f = service.fused(store, track_id, spacing)
        now = "all passes fused"
        fused_passes = [p for p in store.passes(track_id) if p.fused]
        if fused_passes:
            last = dt.datetime.fromisoformat(fused_passes[-1].start_utc)
            cut = (last - dt.timedelta(days=service.WINDOW_DAYS)).isoformat(timespec="seconds")
            if any(p.start_utc <= cut for p in fused_passes):  # an earlier history: the latest window in front
                recent = service.fused(store, track_id, spacing, since=cut)
                history.append({"c": _list(f.chainage), "k": _list(f.stiffness, 1e-6)})
                f = recent
                now = f"the passes of the last {service.WINDOW_DAYS:g} days fused"
    alerts = service.refresh_alerts(store, track_id, spacing)
    passes, changes = [], []
    change_title = "Change of each pass against the fused map"
    if sols:
        # what the engineer sees follows the belief: each pass added to it, its innovation (the
        # belief's update by it); a pass's own estimate on uneven rail is its prior, and against the
        # map it was noise coloured as change
        change_title = "Each new pass's innovation: the belief's update by it"
        for s_ in sols:
            for row in json.loads(s_["summary"]).get("innovation_rows", []):
                changes.append({"start": row["start_utc"], "c": row["c"], "rel": row["change"]})
    for p in store.passes(track_id):
        if not p.fused or sols:
            continue
        rows = np.array(store.estimates(p.id), dtype=float).reshape(-1, 4)
        c = p.scale * rows[:, 0] + p.shift_m
        ok = np.isfinite(f.stiffness)
        ref = np.interp(c, f.chainage[ok], f.stiffness[ok], left=np.nan, right=np.nan) if ok.any() else c * np.nan
        passes.append({"start": p.start_utc, "c": _list(c), "k": _list(rows[:, 1], 1e-6),
                       "rel": _list(rows[:, 1] / ref - 1.0)})
    changes = changes if sols else passes
    # the level graded: the map's (its latest solution), then each pass's own, the latest first
    quality = []
    if sols:
        quality += [dict(q, **{"from": f"the map, {sols[-1]['last_pass_utc'][:10]}"})
                    for q in json.loads(sols[-1]["summary"]).get("quality", [])]
    for p in reversed(store.passes(track_id)[-QUALITY_PASSES:]):
        blob = store.pass_data(p.id)
        if blob is None:
            continue
        try:
            pq = passdata.PassData.from_blob(blob).quality
        except ValueError:  # another format: said in `map solve`, not here
            continue
        quality += [dict(q, **{"from": f"pass {p.id}, {p.start_utc[:10]}"}) for q in pq]
    quality = [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in q.items()}
               for q in quality]
    clean = [{k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in a.items()} for a in alerts]
    data = {"spacing": spacing, "passes": passes, "changes": changes, "history": history, "level": level,
            "alerts": clean, "quality": quality,
            "fused": {"chainage": _list(f.chainage), "k": _list(f.stiffness, 1e-6),
                      "lo": _list(f.stiffness - f.stddev, 1e-6), "hi": _list(f.stiffness + f.stddev, 1e-6)}}
    n_used = int(json.loads(sols[-1]["summary"]).get("belief_passes", sols[-1]["passes"])) if sols else len(passes)
    what = "passes in the map" if sols else "fused passes"
    summary = (f"{n_used} {what} of {len(store.passes(track_id))}, {int(np.sum(f.passes > 0))} sleepers, "
               f"{len(alerts)} alerts; generated by tsma_ros from {store.path.name}")
    page = (_PAGE.replace("__TITLE__", html.escape(track_id)).replace("__SUMMARY__", html.escape(summary))
            .replace("__NOW__", html.escape(now))
            .replace("__CHANGE_TITLE__", html.escape(change_title))
            .replace("__CH__", str(max(40, 14 * len(changes) + 4)))
            .replace("__DATA__", json.dumps(data).replace("</", "<\\/")))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page)
    return out
