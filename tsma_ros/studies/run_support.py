"""Evaluation study 4.14 (issue 35, item 2): one pass's support solved along the whole run, on smooth rail.

Every case is one pass at 120 km/h over smooth rail, 3 % noise, the converged two-layer truth, replayed
twice through `tsma replay --solver sleepers`: with `sleepers.smoother: phase` (the phases' profile,
what the train publishes live) and with the default `run` (trackmap/run_support.py: the joint solve of
the run alone, the rail held smooth, the sleeper grid's offset and scale read from the ripple along the
run and refined). The cases: field-like-7 started 0-8 m on (study 4.2c's starts), field-like 11-16
(11 and 12 held out: no setting was chosen on them), idealised-140m, the recording begun in motion
(4.1b), the full bogie with the sensor at the frame centre (4.6), the vehicle 3 % off (4.5, two
draws), the railpad 400 MN/m where the model has 600 (4.9), and the odometry 0.2 m and 2 per mille off
(under half a sleeper at the start: the truth's grid names the sleepers). The bound beside each is the
run's own posterior: its median sigma per sleeper, with the grid, the load (the vehicle's 3 %) and the
start state marginalised, linearised at the solution.

Run: ``tsma evaluate --study 4.14`` (about 8 minutes on two cores).
"""

from __future__ import annotations

import re
import shutil
import time
from pathlib import Path

import numpy as np

from .. import evaluation, profiles
from ..config import make_config
from ..inference import metrics

ODOMETRY = (0.2, 1.002)  # m, scale: the odometer's error in the last case


def _cases() -> list[tuple[evaluation.Case, tuple[float, float]]]:
    track = make_config().track
    fl = profiles.field_like(track, length_m=75.0, seed=7)
    C = evaluation.Case
    bogie = (("vehicle", "model", "bogie"), ("vehicle", "wheelbase", 2.5), ("vehicle", "sensor_x", 0.0))
    exact = (0.0, 1.0)
    out = [(C("4.2c", f"field-like-7, start +{off:g} m", fl, start_offset_m=off), exact)
           for off in (0.0, 2.0, 4.0, 6.0, 8.0)]
    out += [(C("4.2b", f"field-like-{s}" + (" (held out)" if s in (11, 12) else ""),
               profiles.field_like(track, length_m=75.0, seed=s)), exact) for s in (11, 12, 13, 14, 15, 16)]
    out += [(C("4.1", "idealised-140m", profiles.idealised_140m(track)), exact),
            (C("4.1b", "field-like-7, recording begun in motion", fl, in_motion_m=1.5), exact),
            (C("4.6", "field-like-7, full bogie, sensor at the centre", fl, truth=bogie), exact),
            (C("4.5", "field-like-7, vehicle 3 % off (draw 1)", fl, vehicle_uncertainty=0.03, uncertainty_seed=1),
             exact),
            (C("4.5", "field-like-7, vehicle 3 % off (draw 2)", fl, vehicle_uncertainty=0.03, uncertainty_seed=2),
             exact),
            (C("4.9", "field-like-7, pad 400 MN/m, the model's 600", fl, truth=(("track", "pad_stiffness", 400.0e6),),
               settings=(("track", "pad_stiffness", 600.0e6),)), exact),
            (C("odometry", "field-like-7, start +6 m, odometry 0.2 m and 2 per mille off", fl, start_offset_m=6.0),
             ODOMETRY)]
    return out


def _score(out: Path, prof: profiles.Profile) -> dict:
    d = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    c, k, sd = d["chainage_m"], d["stiffness_n_per_m"], d["stddev_n_per_m"]
    kt = np.interp(c, prof.chainage, prof.stiffness)
    e = np.abs(k - kt)
    return {"rel": metrics.relative_rms(kt, k), "in1": float(np.mean(e <= sd)), "in2": float(np.mean(e <= 2 * sd)),
            "sd": float(np.median(sd / k)), "n": int(c.size), "inside": int(np.sum(e <= sd))}


def run(work: Path) -> list[dict]:
    from ..replay import replay

    base = make_config()
    rows = []
    for case, odo in _cases():
        bag = work / re.sub(r"[^A-Za-z0-9+.-]+", "_", f"{case.study}-{case.name}")
        cfg = evaluation.case_bag(case, bag, base, odo)
        row = {"study": case.study, "case": case.name}
        for smoother in ("phase", "run"):
            out = bag.with_name(f"{bag.name}-{smoother}")
            shutil.rmtree(out, ignore_errors=True)
            t0 = time.perf_counter()
            s = replay(bag, out, cfg.replace(sleepers={"smoother": smoother}), solver="sleepers", progress=False)
            row[smoother] = _score(out, case.profile) | {"wall": time.perf_counter() - t0, "phases_s": s.wall_s,
                                                         "run_s": s.run_solve_s, "notes": s.profile_notes}
        note = next((n for n in row["run"]["notes"] if "solved along the run" in n), "")
        got = re.search(r"the sleeper grid ([-+]\d+) mm and ([-+][\d.]+) per mille", note)
        row["grid"] = f"{got[1]} mm, {got[2]} per mille" if got else "not solved: " + "; ".join(row["run"]["notes"])
        rows.append(row)
        print(f"{case.study} {case.name}: phases {100 * row['phase']['rel']:.2f} %, "
              f"run {100 * row['run']['rel']:.2f} % (+-1 sigma {100 * row['run']['in1']:.0f} %), "
              f"{row['run']['run_s']:.1f} s", flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["", "## Study 4.14: one pass's support solved along the run, on smooth rail (issue 35, item 2)", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "",
             "| study | case | phases: relative RMS, ±1σ | the run's: relative RMS | ±1σ | ±2σ | bound: median σ | "
             "the grid found | the run's solve (s) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        p, q = r["phase"], r["run"]
        lines.append(f"| {r['study']} | {r['case']} | {100 * p['rel']:.2f} %, {100 * p['in1']:.0f} % | "
                     f"{100 * q['rel']:.2f} % | {100 * q['in1']:.0f} % | {100 * q['in2']:.0f} % | "
                     f"{100 * q['sd']:.2f} % | {r['grid']} | {q['run_s']:.1f} |")
    inside = sum(r["run"]["inside"] for r in rows)
    n = sum(r["run"]["n"] for r in rows)
    starts = [r for r in rows if r["study"] == "4.2c"]
    p_in = sum(r["phase"]["inside"] for r in rows) / max(sum(r["phase"]["n"] for r in rows), 1)
    lines += ["", f"Pooled over the {len(rows)} cases, the truth is inside the run's ±1σ at "
              f"{100 * inside / max(n, 1):.0f} % of {n} sleepers (the phases': {100 * p_in:.0f} %). "
              "Study 4.2c's starts: "
              + ", ".join(f"{100 * r['run']['rel']:.2f} %" for r in starts) + " (the phases': "
              + ", ".join(f"{100 * r['phase']['rel']:.2f} %" for r in starts) + "; target each ≤ 2 %).",
              "", "What the run's sigma leaves out: the vehicle's properties other than the carriage's load (with "
              "the vehicle 3 % off it covers the truth less often), the railpad (held as configured: with it "
              "50 % off, the support is off by more than the sigma says), and the inference model's own error "
              "(on idealised-140m's uniform stretches the smoothing prior narrows the sigma below it)."]
    return "\n".join(lines) + "\n"
