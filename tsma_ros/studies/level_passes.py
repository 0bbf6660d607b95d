"""Evaluation study 4.13 (issue 35): the rail's level against the number of passes, and against
the accelerometer's place on a full bogie.

Study 4.11's track: field-like-7 (75 m), the low spectrum x0.5 (rail seed 1), converged two-layer
truth, a 2e-3 m/s^2 sensor floor. One pass at 120 km/h, the carriage at its nominal load and the
odometry exact, through `tsma replay` (its loaded level solved along the run, and stitched from the
phases as live); 2, 4 and 6 of study 4.11's passes (100-140 km/h, loads -8 to +30 % not given,
odometry offsets up to 1.3 m and scale errors up to 0.2 %) through `tsma batch` and `tsma map
solve` (the unloaded level, scored in the truth's frame). Then one pass with the full bogie
(``vehicle.model: bogie``, its wheelsets 3 m apart) and the accelerometer at the frame's centre and
over the leading wheelset. The D1 band is model/irregularity.band_passed's, over each level's
record less 3 m at either end. Two bounds (studies/level_bound.py): the beam model's, linearised
with the support, the load and the start state unknown (the half bogie's one pass, and the joint
solve's), and the level smoother's own model's (``smoother_bound``, the load known) for the run's
record begun at rest, as these are, and begun in motion.

Run: ``tsma evaluate --study 4.13`` (about 6 minutes on two cores).
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from .. import profiles, synthetic
from ..config import Config, make_config
from ..model import irregularity as irr
from . import level_bound

# the bound (studies/level_bound.py, recomputed 2026-12-24): one pass's loaded level (its reduced
# normal equations' route; the dense route gives 0.170), and the unloaded level of 2, 4, 6 passes
BOUND = {1: 0.107, 2: 0.012, 4: 0.008, 6: 0.008}
ALIGN_M = 1.5  # m searched either way to put a level's frame onto the truth's
SENSORS = (0.0, 1.5)  # m from the frame centre: its centre, over the leading wheelset (wheelbase 3 m)


def _scores(c: np.ndarray, y: np.ndarray, truth_at) -> dict:
    """D1 scores of the level y at c against ``truth_at(c)``; and again with the level's frame moved
    onto the truth's (the shift within ALIGN_M that correlates best): what is left once which
    sleeper is which is known (a map's frame is its passes' mean odometry, up to a metre off)."""
    inner = (c > c[0] + 3.0) & (c < c[-1] - 3.0)

    def score(shift: float) -> tuple[float, float, float]:
        e, t = (irr.band_passed(irr.Irregularity(c, v)) for v in (y, truth_at(c - shift)))
        return (float(np.corrcoef(e[inner], t[inner])[0, 1]), float(np.std((e - t)[inner]) / np.std(t[inner])),
                float(np.std(e[inner]) / np.std(t[inner])))

    corr, err, ratio = score(0.0)
    shifts = np.arange(-ALIGN_M, ALIGN_M + 1e-9, 0.01)
    best = max(shifts, key=lambda d: score(float(d))[0])
    ac, ae, _ = score(float(best))
    return {"corr": corr, "err": err, "std_ratio": ratio, "shift": float(best), "corr_aligned": ac, "err_aligned": ae}


def _one_pass(work: Path, name: str, prof, level, cfg: Config, truth_cfg: Config) -> list[dict]:
    from ..replay import replay

    d = synthetic.simulate_drive(prof, truth_cfg, 120.0, 0.0, 1001, irregularity=level, noise_abs=2e-3)
    bag = work / name
    synthetic.write_bag(d, prof, bag, truth_cfg.integrator.dt)
    rows = []
    for smoother in ("phase", "run"):
        t = time.perf_counter()
        out = work / f"{name}-{smoother}"
        replay(bag, out, cfg.replace(geometry={"smoother": smoother}), solver="sleepers", progress=False)
        g = np.genfromtxt(out / "geometry.csv", delimiter=",", names=True)
        c, y = g["chainage_m"], g["level_m"]
        row = {"case": name, "passes": 1, "method": f"one pass, {smoother}", "wall_s": time.perf_counter() - t,
               **_scores(c, y, lambda x: synthetic.loaded_level(prof, truth_cfg, level, x))}
        if smoother == "run":
            row["smoother_bound"] = tuple(level_bound.smoother_bound(
                dataclasses.asdict(cfg.vehicle), start, x0=float(prof.chainage[0]), x1=float(prof.chainage[-1]),
                edge_m=3.0) for start in ("at rest", "in motion"))
        rows.append(row)
    return rows


def _joint(work: Path, prof, level, cfg: Config) -> list[dict]:
    from ..evaluation import JOINT_LOADS, JOINT_SPEEDS
    from ..trackmap import batch
    from ..trackmap import solve as jsolve
    from ..trackmap.store import MapStore

    rng = np.random.default_rng(5)  # study 4.11's odometry
    offs, scales = rng.uniform(-1.3, 1.3, 9), 1.0 + rng.uniform(-0.002, 0.002, 9)
    bags = []
    for i in range(6):
        c = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + JOINT_LOADS[i])})
        d = synthetic.simulate_drive(prof, c, JOINT_SPEEDS[i], 0.0, 100 + i, irregularity=level, noise_abs=2e-3)
        bag = work / f"joint-{i}"
        synthetic.write_bag(d, prof, bag, cfg.integrator.dt, t0_ns=synthetic.T0_NS + i * 86_400 * 10**9,
                            odometry=(float(offs[i]), float(scales[i])))
        bags.append(bag)
    rows = []
    for n in (2, 4, 6):
        db = work / f"joint-{n}.sqlite"
        t = time.perf_counter()
        batch.run([str(b) for b in bags[:n]], str(db), "T", workers=2, progress=False)
        store = MapStore(db)
        ms = jsolve.solve_map(store, "T", workers=2)
        geo = store.solution_geometry(ms.solution_id)
        store.close()
        rows.append({"case": "study 4.11's passes", "passes": n, "method": f"joint solve of {n} passes (unloaded)",
                     "wall_s": time.perf_counter() - t,
                     **_scores(geo[:, 0], geo[:, 1], lambda x: np.interp(x, level.chainage, level.level))})
    return rows


def run(work: Path) -> list[dict]:
    cfg = make_config()
    prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
    level = irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=1, scale=0.5)
    rows = _one_pass(work, "half bogie", prof, level, cfg, cfg)
    rows += _joint(work, prof, level, cfg)
    for x in SENSORS:
        bc = cfg.replace(vehicle={"model": "bogie", "sensor_x": x})
        rows += [dict(r, case=f"full bogie, sensor {x:+.1f} m") for r in
                 _one_pass(work, f"bogie-{x:+.1f}", dataclasses.replace(prof), level, bc, bc)]
    return rows


def markdown(rows: list[dict]) -> str:
    lines = ["", "## Study 4.13: the rail's level against the number of passes and the sensor's place (issue 35)", "",
             __doc__.split("\n\n")[1].replace("\n", " "), "",
             "| case | passes | method | D1 correlation | D1 error / truth's | bound: beam model | "
             "bound: smoother's model, at rest / in motion | D1 std / truth's | "
             "frame onto the truth's: shift, correlation, error | time |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        b = BOUND.get(r["passes"]) if r["method"] != "one pass, phase" and not r["case"].startswith("full bogie") \
            else None
        sb = r.get("smoother_bound")
        sbt = f"{sb[0]:.3f} / {sb[1]:.3f}" if sb else ""
        lines.append(f"| {r['case']} | {r['passes']} | {r['method']} | {r['corr']:.3f} | {r['err']:.3f} | "
                     f"{'' if b is None else f'{b:.3f}'} | {sbt} | {r['std_ratio']:.2f} | {r['shift']:+.2f} m, "
                     f"{r['corr_aligned']:.3f}, {r['err_aligned']:.3f} | {r['wall_s']:.0f} s |")
    lines += ["", "One pass is the loaded level against the truth's loaded level; the joint solve's the unloaded "
              "level against the rail's own. The bound of one pass is its loaded level's.", ""]
    return "\n".join(lines)
