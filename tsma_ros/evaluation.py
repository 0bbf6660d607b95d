"""`tsma evaluate`: the paper's Section 4 studies at a scale that runs on this machine.

Every case simulates a drive over a known profile with the converged reference model (never the
inference model: synthetic.py), writes it as a bag, and replays it through the same pipeline as
`tsma replay`, then scores the inferred profile against the truth.
"""

from __future__ import annotations

import dataclasses
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from . import profiles, synthetic
from .config import VEHICLE_PROPERTIES, Config, make_config
from .inference import metrics
from .replay import replay

# The paper's forward model (one plain Hermite element per bay, Wilson-theta at 1 ms) as the
# inference model, on the same converged truth: what it costs.
PAPER_MODEL = (("track", "elements_per_bay", 1), ("track", "load_point_flexibility", False),
               ("integrator", "scheme", "wilson"), ("integrator", "substeps", 1))

PAPER = {
    "e_rss_swedish": 52_176.0,  # N/m/m, 1.5 km of Swedish RSMV data, population 400
    "idealised_hours": 11.0,  # 140 m, population 750, Matlab
    "swedish_hours": 40.0,  # 1.5 km, population 400
}


class EvaluationError(RuntimeError):
    pass


@dataclass
class Case:
    study: str
    name: str
    profile: profiles.Profile
    noise: float = 0.03
    population: int = 100
    seed: int = 0
    vehicle_uncertainty: float = 0.0
    uncertainty_seed: int = 0
    solver: str = "ce"
    # the recording begins this far into the drive: the train already moving, not at rest
    in_motion_m: float = 0.0
    start_offset_m: float = 0.0  # the drive starts (at rest) this far beyond the default start
    settings: tuple[tuple[str, str, object], ...] = ()  # (section, key, value) overrides of the config
    truth: tuple[tuple[str, str, object], ...] = ()  # overrides of the simulated truth (and the inference's)
    result: dict = field(default_factory=dict)

    def key(self) -> tuple:
        """Cases with the same key are the same run (e.g. population 100 = CE seed 0)."""
        pop = self.population if self.solver == "ce" else 0  # only CE has a population
        seed = self.seed if self.solver == "ce" else 0  # nor uses a random seed
        return (self.solver, self.profile.name, self.noise, pop, seed, self.vehicle_uncertainty,
                self.uncertainty_seed, self.in_motion_m, self.start_offset_m, self.settings, self.truth)


def perturbed_vehicle(cfg: Config, level: float, seed: int) -> Config:
    """The inference model's vehicle with Gaussian relative errors on every mass, stiffness, damping."""
    if level <= 0:
        return cfg
    rng = np.random.default_rng([seed, 4242])
    v = {}
    for key in VEHICLE_PROPERTIES:
        v[key] = float(getattr(cfg.vehicle, key) * max(0.5, 1.0 + level * rng.standard_normal()))
    return cfg.replace(vehicle=v)


def feature_errors(prof: profiles.Profile, c: np.ndarray, k: np.ndarray,
                   kinds: tuple[str, ...] = ("soft_spot", "hanging_sleeper")) -> list[tuple[str, float, float, bool]]:
    """For each soft feature inside the inferred span: (kind, chainage, location error in sleepers, found).

    The feature is found where the inferred profile's lowest sleeper within 6 sleepers of the true
    location is at least 5 % below the median of the 30 sleepers around it.
    """
    Ls = prof.sleeper_spacing
    out = []
    for f in prof.features:
        if f.kind not in kinds or not (c.min() + 3 * Ls <= f.chainage_m <= c.max() - 3 * Ls):
            continue
        near = np.abs(c - f.chainage_m) <= 6 * Ls + 1e-9
        if not near.any():
            continue
        idx = np.flatnonzero(near)
        j = idx[np.argmin(k[idx])]
        local = np.median(k[np.abs(c - f.chainage_m) <= 15 * Ls])
        found = k[j] < 0.95 * local
        out.append((f.kind, f.chainage_m, abs(c[j] - f.chainage_m) / Ls, bool(found)))
    return out


def case_bag(case: Case, bag: Path, base_cfg: Config, odometry: tuple[float, float] = (0.0, 1.0)) -> Config:
    """The case's drive on its truth (the converged reference), written to ``bag`` (the odometer's
    offset and scale ``odometry``); returns the config the case infers with."""
    cfg_true = base_cfg.replace(track={"sleeper_spacing": case.profile.sleeper_spacing,
                                       "sleeper_offset": case.profile.sleeper_offset})
    for section, key, value in case.truth:
        cfg_true = cfg_true.replace(**{section: {key: value}})
    start = synthetic.default_range(case.profile)[0] + case.start_offset_m if case.start_offset_m else None
    drive = synthetic.simulate_drive(case.profile, cfg_true, 120.0, case.noise, case.seed + 1000, start_m=start)
    if case.in_motion_m > 0:
        drive = synthetic.recorded_from(drive, case.in_motion_m)
    synthetic.write_bag(drive, case.profile, bag, cfg_true.integrator.dt, odometry=odometry)
    cfg_inf = perturbed_vehicle(cfg_true, case.vehicle_uncertainty, case.uncertainty_seed)
    cfg_inf = cfg_inf.replace(ce={"population": case.population})
    for section, key, value in case.settings:
        cfg_inf = cfg_inf.replace(**{section: {key: value}})
    return cfg_inf


def run_case(case: Case, work: Path, base_cfg: Config) -> dict:
    bag = work / f"{case.study}-{case.name}-{case.solver}".replace(" ", "_").replace("%", "pct")
    cfg_inf = case_bag(case, bag, base_cfg)
    out = bag.with_name(bag.name + "-out")
    t0 = time.perf_counter()
    summary = replay(bag, out, cfg_inf, seed=case.seed, solver=case.solver, progress=False)
    wall = time.perf_counter() - t0
    data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
    c, k = np.atleast_1d(data["chainage_m"]), np.atleast_1d(data["stiffness_n_per_m"])
    sd = np.atleast_1d(data["stddev_n_per_m"])
    kt = np.interp(c, case.profile.chainage, case.profile.stiffness)
    feats = feature_errors(case.profile, c, k)
    res = {
        "e_rss": metrics.e_rss(kt, k, case.profile.sleeper_spacing),
        "rel_rms": metrics.relative_rms(kt, k),
        "wall_s": wall,
        "rtf": summary.rtf,
        "length_m": summary.track_m,
        "phases": f"{summary.inferred}/{summary.phases}",
        "features": feats,
        "inside_1sigma": int(np.sum(np.abs(k - kt) <= sd)),
        "sleepers_cfg": cfg_inf.sleepers,
        "c": c, "k": k, "kt": kt,
    }
    case.result = res
    return res


def passes_study(work: Path, base_cfg: Config, odometry: str = "realistic") -> dict:
    """Study 4.7 (issue 16): many passes over one track, fused in the track map.

    Six passes of field-like-7 (75 m) in two epochs 60 days apart, three each, at 100-140 km/h, each
    with its own noise and odometry error (offset up to +-3 m, scale up to +-0.5 %), truth from
    the reference fidelity, the sleepers solver; in the second epoch a new 35 % loss over three
    sleepers at 40.0 m. ``odometry="whole_sleepers"`` gives every pass an offset of a whole number
    of sleepers and no scale error instead: the inference itself assumes the odometry knows where
    the sleepers are to a fraction of a sleeper. Reported: the first epoch fused against one pass, the alignment found
    against the odometry error given, the loss found, false alerts; and the error of 1, 2, 4 and
    8 passes fused (epoch 1's track only), and the smallest loss that 4 passes per window detect.
    """
    from .trackmap import fusion, service
    from .trackmap.store import MapStore, content_hash

    track = base_cfg.track
    prof = profiles.field_like(track, length_m=75.0, seed=7)
    at = 40.0
    rng = np.random.default_rng(2026)
    day_ns = 86_400 * 10**9

    def drive(name: str, k: np.ndarray, day: float, speed: float, seed: int) -> tuple[Path, tuple[float, float]]:
        p = profiles.Profile(prof.name, k, prof.sleeper_spacing, prof.sleeper_offset, prof.features)
        d = synthetic.simulate_drive(p, base_cfg, speed, 0.03, seed)
        if odometry == "realistic":
            odo = (float(rng.uniform(-3, 3)), float(1 + rng.uniform(-0.005, 0.005)))
        else:
            odo = (float(rng.integers(-5, 6)) * prof.sleeper_spacing, 1.0)
        bag = work / name
        synthetic.write_bag(d, p, bag, base_cfg.integrator.dt, t0_ns=synthetic.T0_NS + int(day * day_ns), odometry=odo)
        return bag, odo

    def infer(bag: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        out = bag.with_name(bag.name + "-out")
        replay(bag, out, base_cfg, solver="sleepers", progress=False)
        data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        return data["chainage_m"], data["stiffness_n_per_m"], data["stddev_n_per_m"]

    def loss(depth: float) -> np.ndarray:
        return prof.stiffness * np.where(np.abs(prof.chainage - at) <= 1.0 * prof.sleeper_spacing + 1e-9,
                                         1.0 - depth, 1.0)

    res: dict = {"single": [], "align": []}
    db = work / f"passes-{odometry}.sqlite"
    store = MapStore(db)
    speeds = [100.0, 120.0, 140.0, 110.0, 130.0, 120.0]
    single_errs = []
    for i in range(6):
        epoch = 0 if i < 3 else 1
        k = prof.stiffness if epoch == 0 else loss(0.35)
        bag, (off, sc) = drive(f"pass-{odometry}-{i}", k, 60.0 * epoch + i, speeds[i], 500 + i)
        c, kk, sd = infer(bag)
        if epoch == 0:  # where its sleepers truly are: the pass aligned to the truth itself
            t = fusion.align(c, kk, prof.chainage, prof.stiffness, track.sleeper_spacing)
            single_errs.append(metrics.relative_rms(np.interp(t.scale * c + t.shift_m, prof.chainage,
                                                              prof.stiffness), kk))
        pid, al = service.ingest(store, "field-like-7", content_hash(bag), str(bag), "sim", synthetic.T0_NS
                                 + int((60.0 * epoch + i) * day_ns), speeds[i] / 3.6, "sleepers", base_cfg, c, kk, sd)
        # How far the map's alignment puts the pass's sleepers from where they are. A pass's own
        # frame is its odometry's, moved by the sleeper grid it found: where each of its sleepers
        # truly is comes from aligning it to the truth itself (T_i), and the map's frame is the first
        # pass's (T_0): the error is |T_0(A_i(c)) - T_i(c)|.
        to_truth = fusion.align(c, kk, prof.chainage, prof.stiffness, track.sleeper_spacing)
        if not res["align"]:
            res["t0"] = to_truth
        t0 = res["t0"]
        got = t0.scale * (al.scale * c + al.shift_m) + t0.shift_m
        want = to_truth.scale * c + to_truth.shift_m
        res["align"].append((i, float(np.max(np.abs(got - want)) / track.sleeper_spacing), (off, sc), al.ok))
    f1 = service.fused(store, "field-like-7", track.sleeper_spacing,
                       until=service.utc(synthetic.T0_NS + int(30 * day_ns)))
    t0 = res.pop("t0")
    ok = f1.passes == 3
    kt = np.interp(t0.scale * f1.chainage[ok] + t0.shift_m, prof.chainage, prof.stiffness)
    res["fused_epoch1"] = metrics.relative_rms(kt, f1.stiffness[ok])
    res["single"] = single_errs
    alerts = service.refresh_alerts(store, "field-like-7", track.sleeper_spacing)
    changes = [a for a in alerts if a["kind"] != "soft_spot"]
    res["alerts"] = [(a["kind"], (t0.scale * a["chainage_m"] + t0.shift_m), a["change_fraction"], a["z"])
                     for a in changes]
    store.close()
    # error against the number of passes: 8 passes of the unchanged track, fused 1, 2, 4 and 8 at a time
    s2 = MapStore(work / f"count-{odometry}.sqlite")
    for i in range(8):
        bag, _ = drive(f"count-{odometry}-{i}", prof.stiffness, i, 100.0 + 40.0 * ((i * 3) % 8) / 7.0, 700 + i)
        c, kk, sd = infer(bag)
        service.ingest(s2, "t", content_hash(bag), str(bag), "sim", synthetic.T0_NS + int(i * day_ns), 30.0, "sleepers",
                       base_cfg, c, kk, sd, refresh=False)
    res["by_count"] = {}
    passes = s2.passes("t")
    for n in (1, 2, 4, 8):
        until = passes[n - 1].start_utc
        f = service.fused(s2, "t", track.sleeper_spacing, until=until)
        okn = f.passes == n
        # the frame is the first pass's odometry: map it back to the truth by aligning the fused
        # profile to the truth itself (scored where all n passes cover)
        al = fusion.align(f.chainage[okn], f.stiffness[okn], prof.chainage, prof.stiffness, track.sleeper_spacing)
        kt = np.interp(al.scale * f.chainage[okn] + al.shift_m, prof.chainage, prof.stiffness)
        res["by_count"][n] = metrics.relative_rms(kt, f.stiffness[okn])
    s2.close()
    # the smallest loss that 4 passes per window detect: 4 passes of the unchanged track, then 4
    # with a loss of each depth over three sleepers at 40.0 m, 60 days on
    before = [drive(f"det-{odometry}-a{i}", prof.stiffness, i, speeds[i % 6], 800 + i)[0] for i in range(4)]
    before = [(b, infer(b)) for b in before]
    res["detect"] = {}
    for depth in (0.10, 0.15, 0.20, 0.25, 0.35):
        s3 = MapStore(work / f"det-{odometry}-{depth:g}.sqlite")
        for i, (b, (c, kk, sd)) in enumerate(before):
            service.ingest(s3, "t", content_hash(b), str(b), "sim", synthetic.T0_NS + int(i * day_ns), 30.0,
                           "sleepers", base_cfg, c, kk, sd, refresh=False)
        for i in range(4):
            b, _ = drive(f"det-{odometry}-{depth:g}-{i}", loss(depth), 60.0 + i, speeds[(i + 2) % 6], 900 + i)
            c, kk, sd = infer(b)
            service.ingest(s3, "t", content_hash(b), str(b), "sim", synthetic.T0_NS + int((60.0 + i) * day_ns), 30.0,
                           "sleepers", base_cfg, c, kk, sd, refresh=False)
        first = s3.passes("t")[0]
        rows = np.array(s3.estimates(first.id), dtype=float)
        to_truth = fusion.align(rows[:, 0], rows[:, 1], prof.chainage, prof.stiffness, track.sleeper_spacing)
        alerts = [a for a in service.refresh_alerts(s3, "t", track.sleeper_spacing) if a["kind"] != "soft_spot"]
        at_truth = [(a["kind"], to_truth.scale * a["chainage_m"] + to_truth.shift_m, a["change_fraction"], a["z"])
                    for a in alerts]
        found = [a for a in at_truth if a[0] == "stiffness_loss" and abs(a[1] - at) <= 2 * track.sleeper_spacing]
        res["detect"][depth] = (found[0] if found else None, [a for a in at_truth if a not in found[:1]])
        s3.close()
    return res


# Issue 18's loaded and aged vehicle: carriage +6 %, secondary stiffer (+6 %) and less damped (-6 %),
# primary softer (-6 %) and more damped (+6 %)
LOADED_AGED = {"mc": 1.06, "ks": 1.06, "cs": 0.94, "kp": 0.94, "cp": 1.06}


def calibration_study(work: Path, base_cfg: Config, quick: bool = False) -> dict:
    """Study 4.8 (issue 18): the vehicle calibrated from its own passes.

    Calibration passes: 100 m of other field-like track (seeds 21-25) at 100, 120, 140, 110 and
    130 km/h, 3 % noise, truth from the reference fidelity, the first three unless said. The pass
    scored is study 4.5's (field-like-7, 75 m, 120 km/h), replayed with the sleepers solver.
    - Study 4.5 again: the inference vehicle with 3 % and 6 % Gaussian errors on every property,
      without and with a calibration (from the erroneous values, `tsma calibrate`'s defaults).
    - The loaded and aged vehicle (LOADED_AGED) against Table 1's values: replayed as configured,
      with the true values, and calibrated from 1, 2, 3 and 5 passes; and calibration started from
      the true values, which should move no parameter by more than its own 2 sigma.
    """
    from .calibrate import calibrate

    track = base_cfg.track
    scored = profiles.field_like(track, length_m=75.0, seed=7)
    speeds = [100.0, 120.0, 140.0, 110.0, 130.0]

    def bag_of(prof: profiles.Profile, cfg: Config, speed: float, seed: int, name: str) -> str:
        bag = work / name
        if not bag.exists():
            d = synthetic.simulate_drive(prof, cfg, speed, 0.03, seed)
            synthetic.write_bag(d, prof, bag, cfg.integrator.dt)
        return str(bag)

    def passes(cfg: Config, tag: str, n: int) -> list[str]:
        return [bag_of(profiles.field_like(track, length_m=100.0, seed=21 + i), cfg, speeds[i], 2100 + i,
                       f"cal-{tag}-{i}") for i in range(n)]

    def score(bag: str, cfg: Config, name: str) -> dict:
        out = work / f"{name}-out"
        summary = replay(bag, out, cfg, solver="sleepers", progress=False, resume=False) if not out.exists() else None
        data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        c, k = np.atleast_1d(data["chainage_m"]), np.atleast_1d(data["stiffness_n_per_m"])
        kt = np.interp(c, scored.chainage, scored.stiffness)
        return {"rel_rms": metrics.relative_rms(kt, k), "features": feature_errors(scored, c, k),
                "vehicle": summary.vehicle if summary is not None else ""}

    def calibrated(bags: list[str], start: Config) -> tuple[Config, dict, float]:
        t0 = time.perf_counter()
        cal = calibrate(bags, start, progress=False)
        return cal.cfg, {"value": cal.value, "std": cal.std, "start": cal.start, "status": cal.status,
                         "rounds": cal.iterations}, time.perf_counter() - t0

    res: dict = {"uncertainty": [], "count": {}}
    table1 = base_cfg
    test = bag_of(scored, table1, 120.0, 1000, "cal-scored-table1")
    res["known"] = score(test, table1, "known")
    cal_bags = passes(table1, "table1", 3)
    for level in (0.03, 0.06):
        for r in range(1 if quick else 5):
            pv = perturbed_vehicle(table1, level, r)
            without = score(test, pv, f"unc-{level}-{r}")
            cfg, info, wall = calibrated(cal_bags, pv)
            res["uncertainty"].append((level, r, without, score(test, cfg, f"unc-{level}-{r}-cal"), info, wall))
    truth = table1.replace(vehicle={k: getattr(table1.vehicle, k) * f for k, f in LOADED_AGED.items()})
    test_l = bag_of(scored, truth, 120.0, 1000, "cal-scored-loaded")
    res["loaded_nominal"] = score(test_l, table1, "loaded-nominal")
    res["loaded_true"] = score(test_l, truth, "loaded-true")
    lbags = passes(truth, "loaded", 5)
    for n in ((3,) if quick else (1, 2, 3, 5)):
        cfg, info, wall = calibrated(lbags[:n], table1)
        res["count"][n] = (score(test_l, cfg, f"loaded-cal{n}"), info, wall)
    _, info, wall = calibrated(lbags[:3], truth)
    res["from_truth"] = (info, wall, {k: getattr(truth.vehicle, k) for k in VEHICLE_PROPERTIES})
    res["truth_vehicle"] = {k: getattr(truth.vehicle, k) for k in VEHICLE_PROPERTIES}
    return res


def pad_study(work: Path, base_cfg: Config, quick: bool = False) -> dict:
    """Study 4.9 (issue 24), the pad: a two-layer truth whose pads are 400 MN/m (the configured
    600 is 50 % high) under field-like-7 (75 m, 120 km/h, 3 % noise, converged truth), replayed with
    the sleepers solver as configured, with the true pad, and with the pad calibrated by `tsma
    calibrate --free pad_stiffness` from three other passes (field-like seeds 21-23, 100 m, at 100,
    120 and 140 km/h): with each pass's grid found from the ripple (the default), and with the
    odometry trusted for the grid (``phases.sleeper_phase: false``) in the passes and the replay."""
    from .calibrate import calibrate

    track = base_cfg.track
    truth = base_cfg.replace(track={"pad_stiffness": 400.0e6})
    scored = profiles.field_like(track, length_m=75.0, seed=7)

    def bag_of(prof: profiles.Profile, speed: float, seed: int, name: str) -> str:
        bag = work / name
        if not bag.exists():
            d = synthetic.simulate_drive(prof, truth, speed, 0.03, seed)
            synthetic.write_bag(d, prof, bag, truth.integrator.dt)
        return str(bag)

    def score(cfg: Config, name: str) -> float:
        out = work / f"pad-{name}-out"
        replay(test, out, cfg, solver="sleepers", progress=False)
        data = np.genfromtxt(out / "profile.csv", delimiter=",", names=True)
        c, k = np.atleast_1d(data["chainage_m"]), np.atleast_1d(data["stiffness_n_per_m"])
        return metrics.relative_rms(np.interp(c, scored.chainage, scored.stiffness), k)

    test = bag_of(scored, 120.0, 1000, "pad-scored")
    res: dict = {"configured": score(base_cfg, "configured"), "true_pad": score(truth, "true")}
    bags = [bag_of(profiles.field_like(track, length_m=100.0, seed=21 + i), v, 2100 + i, f"pad-cal-{i}")
            for i, v in enumerate((100.0, 120.0, 140.0))]
    known = {"phases": {"sleeper_phase": False}}
    for label, start in (("grid found", base_cfg), ("grid known", base_cfg.replace(**known))):
        t0 = time.perf_counter()
        cal = calibrate(bags, start, free=("pad_stiffness",), progress=False)
        res[label] = {"pad": cal.value["pad_stiffness"], "std": cal.std.get("pad_stiffness", float("nan")),
                      "status": cal.status["pad_stiffness"], "rounds": cal.iterations,
                      "wall": time.perf_counter() - t0, "rel_rms": score(cal.cfg, label.replace(" ", "-"))}
    res["true_pad_known_grid"] = score(truth.replace(**known), "true-known")
    return res


def _pad_markdown(r: dict) -> str:
    if not r:
        return ""
    lines = ["", "## Study 4.9: calibrating the pad (issue 24)", "",
             "Two-layer truth with 400 MN/m pads (converged, 3 % noise, 120 km/h, field-like-7), the model "
             "configured with 600 MN/m; `tsma calibrate --free pad_stiffness` on three other passes (field-like "
             "seeds 21-23, 100 m, 100/120/140 km/h; targets: <= 3 % after calibration, the pad within 15 %).", "",
             f"- replayed as configured (pad 600 MN/m): relative RMS {100 * r['configured']:.2f} %; with the true "
             f"pad: {100 * r['true_pad']:.2f} % (the grid found), {100 * r['true_pad_known_grid']:.2f} % (the "
             "odometry trusted for the grid).", ""]
    lines += ["| grid in the passes and the replay | pad (MN/m) | its std | status | rounds | wall (s) | "
              "relative RMS after |", "|---|---|---|---|---|---|---|"]
    for label in ("grid found", "grid known"):
        c = r[label]
        lines.append(f"| {label} | {c['pad'] / 1e6:.1f} ({100 * (c['pad'] / 400e6 - 1):+.1f} % from the "
                     f"truth) | {c['std'] / 1e6:.1f} | {c['status']} | {c['rounds']} | {c['wall']:.0f} | "
                     f"{100 * c['rel_rms']:.2f} % |")
    return "\n".join(lines) + "\n"


LAGS = (0, 1, 2)


def lag_study(work: Path, base_cfg: Config, quick: bool = False) -> list[dict]:
    """The smoother's lag (``phases.lag``) against accuracy, coverage, delay and speed: the sleepers
    solver on the idealised profile and two field-like ones (study 4.2b's length), converged truth,
    3 % noise, 120 km/h; one drive per profile, replayed once per lag."""
    track = base_cfg.track
    length = 60.0 if quick else 75.0
    profs = [profiles.idealised_140m(track), profiles.field_like(track, length_m=length, seed=7),
             profiles.field_like(track, length_m=length, seed=13)]
    rows = []
    for prof in profs:
        for lag in LAGS:
            case = Case("4.12 smoother lag", f"{prof.name}, lag {lag}", prof, solver="sleepers",
                        settings=(("phases", "lag", lag),))
            r = run_case(case, work, base_cfg)
            rows.append({"profile": prof.name, "lag": lag, "rel_rms": r["rel_rms"], "rtf": r["rtf"],
                         "inside": r["inside_1sigma"], "n": int(r["c"].size)})
    return rows


def _lag_markdown(rows: list[dict], cfg: Config) -> str:
    if not rows:
        return ""
    ph = cfg.phases
    phase_m = ph.kept * cfg.track.sleeper_spacing
    lines = ["", "## 4.12 The smoother's lag (`phases.lag`)", "",
             "The sleepers solver with its fixed-lag smoother (inference/belief.py): a sleeper is final, and "
             f"published, `lag` phases after the phase that kept it. Converged truth, 3% noise, 120 km/h; the "
             f"delay is counted from when the train passes the sleeper (a phase is {phase_m:.2f} m). Coverage: "
             "the truth within the published +-1 sigma.", "",
             "| lag | delay (phases / m at most) | " + " | ".join(sorted({r['profile'] for r in rows}, key=str))
             + " | +-1 sigma coverage | RTF (mean) |",
             "|---|---|" + "---|" * len({r["profile"] for r in rows}) + "---|---|"]
    names = sorted({r["profile"] for r in rows}, key=str)
    for lag in sorted({r["lag"] for r in rows}):
        mine = [r for r in rows if r["lag"] == lag]
        acc = " | ".join(f"{100 * next(r['rel_rms'] for r in mine if r['profile'] == nm):.2f} %" for nm in names)
        cover = sum(r["inside"] for r in mine) / max(sum(r["n"] for r in mine), 1)
        rtf = float(np.mean([r["rtf"] for r in mine]))
        lines.append(f"| {lag} | {lag + 1} / {(lag + 1) * phase_m:.1f} | {acc} | {100 * cover:.0f} % | {rtf:.2f} |")
    return "\n".join(lines) + "\n"


def _calibration_markdown(r: dict) -> str:
    if not r:
        return ""

    def feats(x: dict) -> str:
        f = x["features"]
        if not f:
            return "-"
        return ", ".join(f"{k.replace('_', ' ')} {e:.0f}" + ("" if ok else " (missed)") for k, _, e, ok in f)

    lines = ["", "## Study 4.8: the vehicle calibrated from its own passes (issue 18)", "",
             "Calibration (`tsma calibrate`, its defaults: mc, mb, mw, cp, kp, ks free, a 10% prior) from 100 m "
             "passes of other field-like track (seeds 21-25) at 100, 120, 140, 110 and 130 km/h (the first three "
             "unless said), 3% noise, truth from the reference fidelity. Scored: study 4.5's pass (field-like-7, "
             "75 m, 120 km/h), `--solver sleepers`.", "",
             f"Known vehicle (Table 1, the truth): {100 * r['known']['rel_rms']:.2f}%.", "",
             "| vehicle error | repeat | without calibration | with calibration | within 1 point of the known "
             "vehicle | calibration wall (s) |", "|---|---|---|---|---|---|"]
    for level, rep, wo, wi, _info, wall in r["uncertainty"]:
        ok = abs(wi["rel_rms"] - r["known"]["rel_rms"]) <= 0.01
        lines.append(f"| {100 * level:g}% | {rep + 1} | {100 * wo['rel_rms']:.2f}% | {100 * wi['rel_rms']:.2f}% | "
                     f"{'yes' if ok else 'no'} | {wall:.0f} |")
    lines += ["", "The loaded and aged vehicle (carriage +6%, ks +6%, cs -6%, kp -6%, cp +6%) replayed with Table 1's "
              f"values: {100 * r['loaded_nominal']['rel_rms']:.2f}% (features, location error in sleepers: "
              f"{feats(r['loaded_nominal'])}); with the true values: {100 * r['loaded_true']['rel_rms']:.2f}% "
              f"({feats(r['loaded_true'])}). Calibrated from n passes:", "",
              "| passes | relative RMS | features (sleepers off) | wall (s) | " + " | ".join(
                  f"{n} (true {100 * (r['truth_vehicle'][n] / _table1()[n] - 1):+.0f}%)"
                  for n in ("mc", "mb", "mw", "cp", "kp", "ks")) + " |",
              "|---|---|---|---|" + "---|" * 6]
    for n, (sc, info, wall) in r["count"].items():
        cells = []
        for p in ("mc", "mb", "mw", "cp", "kp", "ks"):
            v, sd = info["value"][p], info["std"].get(p, float("nan"))
            cells.append(f"{100 * (v / info['start'][p] - 1):+.1f} ± {100 * sd / v:.1f}%")
        lines.append(f"| {n} | {100 * sc['rel_rms']:.2f}% | {feats(sc)} | {wall:.0f} | " + " | ".join(cells) + " |")
    info, wall, tv = r["from_truth"]
    moves = []
    for p in ("mc", "mb", "mw", "cp", "kp", "ks"):
        v, sd = info["value"][p], info["std"].get(p, float("nan"))
        moves.append(f"{p} {100 * (v / tv[p] - 1):+.1f}% ({abs(v - tv[p]) / sd:.1f}σ)")
    lines += ["", f"Started from the true values (3 passes, {wall:.0f} s), calibration moves them by: "
              + ", ".join(moves) + "."]
    return "\n".join(lines) + "\n"


def _table1() -> dict:
    from .config import Vehicle

    v = Vehicle()
    return {k: getattr(v, k) for k in VEHICLE_PROPERTIES}


def base_cfg_sleepers(cases: list[Case]):
    """The sleepers settings the evaluation ran with (the same for every case)."""
    return next(c.result["sleepers_cfg"] for c in cases if c.result)


def build_cases(quick: bool, track) -> list[Case]:
    # The paper's 350 m field sections would take hours here at population 100 (most field phases
    # need CE's retries); 75 m of field-like track, five seeds, keeps the whole study to minutes.
    field_len = 60.0 if quick else 75.0
    seeds = [0, 1] if quick else [0, 1, 2, 3, 4]
    pops = [25, 100] if quick else [25, 50, 100, 200]
    noises = [0.0, 0.10] if quick else [0.0, 0.01, 0.03, 0.05, 0.10]
    repeats = 1 if quick else 5  # the paper's five repeats per level
    cases = [Case("4.1 idealised", "idealised-140m", profiles.idealised_140m(track))]
    fl = profiles.field_like(track, length_m=field_len, seed=7)
    for prof in (cases[0].profile, fl):
        cases.append(Case("4.0 the paper's forward model", f"{prof.name}, paper's model", prof, settings=PAPER_MODEL))
    for s in seeds:
        cases.append(Case("4.2 field-like", f"CE seed {s}", fl, seed=s))
    # Profiles no setting was chosen on (field-like-7 is the one every study above uses, and seeds
    # 11 and 12 calibrated sleepers.std_inflation): do the figures carry over to other track?
    for s in ([13] if quick else [13, 14, 15, 16]):
        other = profiles.field_like(track, length_m=field_len, seed=s)
        cases.append(Case("4.2b other field-like profiles", other.name, other))
    # Where the first phase falls decides how well the level is found, and every later phase keeps
    # that level: the same track, the drive started further on (the phases then fall elsewhere on
    # the features too; 8.2 m is one phase).
    for off in ([4.0] if quick else [2.0, 4.0, 6.0, 8.0]):
        cases.append(Case("4.2c start of the drive", f"start +{off:g} m", fl, start_offset_m=off))
    # A train's recording starts with the vehicle in motion, not in the static equilibrium the
    # first phase assumes (the simulated drives start at rest): 1.5 m in, the start transient of
    # the simulated drive is still ringing. With and without the start-state correction.
    ideal = cases[0].profile
    for prof in (ideal, fl):
        for on in (True, False):
            cases.append(Case("4.1b recording begins in motion",
                              f"{prof.name}{'' if on else ', no state correction'}", prof, in_motion_m=1.5,
                              settings=() if on else (("phases", "state_correction", False),)))
    # A real bogie (issue 14): two wheelsets 2.5 m apart under a pitching frame, the sensor at the
    # frame centre or above the leading axle; inferred with the bogie model and, to show what the
    # mismatch costs, with the paper's half-bogie.
    for prof in [fl] + [profiles.field_like(track, length_m=field_len, seed=s) for s in ([] if quick else [13, 14])]:
        for sx, where in ((0.0, "centre"), (1.25, "above the leading axle")):
            truth = (("vehicle", "model", "bogie"), ("vehicle", "wheelbase", 2.5), ("vehicle", "sensor_x", sx))
            cases.append(Case("4.6 vehicle", f"{prof.name}, sensor at the {where}, bogie model", prof, truth=truth))
            if prof is fl:
                cases.append(Case("4.6 vehicle", f"{prof.name}, sensor at the {where}, half-bogie model", prof,
                                  truth=truth, settings=(("vehicle", "model", "half_bogie"),)))
    # Study 4.9 (issue 24): real track is rail, railpad, sleeper and ballast. The truth is the
    # two-layer track (the default: pad 600 MN/m, sleeper 300 kg), its substructure chosen so that
    # the series stiffness is the profile; inferred with the right pad, with the pad 50 % high
    # (truth 400 MN/m), and with the paper's single spring; and a single-layer truth and model.
    for label, truth, settings in (
            ("two-layer truth and model", (), ()),
            ("two-layer truth pad 400 MN/m, model's 600", (("track", "pad_stiffness", 400.0e6),),
             (("track", "pad_stiffness", 600.0e6),)),
            ("two-layer truth, the paper's single spring", (), (("track", "model", "single_layer"),)),
            ("single-layer truth and model", (("track", "model", "single_layer"),), ())):
        cases.append(Case("4.9 two-layer track", f"{fl.name}, {label}", fl, truth=truth, settings=settings))
    for p in pops:
        cases.append(Case("4.3 population", f"population {p}", fl, population=p))
    for n in noises:
        cases.append(Case("4.4 noise", f"noise {100 * n:g}%", fl, noise=n))
    for level in (0.03, 0.06):
        for r in range(repeats):
            cases.append(Case("4.5 vehicle uncertainty", f"{100 * level:g}% repeat {r + 1}", fl,
                              vehicle_uncertainty=level, uncertainty_seed=r))
    # the sleeper-by-sleeper solver beside CE on every case
    return cases + [dataclasses.replace(c, solver="sleepers", result={}) for c in cases]


def _plot(cases: list[Case], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len({cs.profile.name for cs in cases}) > 1:  # one panel per profile, each with its truth
        fig, axes = plt.subplots(len(cases), 1, figsize=(11, 2.6 * len(cases)), squeeze=False)
        for ax, cs in zip(axes[:, 0], cases, strict=True):
            ax.plot(cs.profile.chainage, cs.profile.stiffness / 1e6, "k-", lw=1.4, label="true")
            ax.plot(cs.result["c"], cs.result["k"] / 1e6, ".-", ms=2, lw=0.8,
                    label=f"{cs.name}: {100 * cs.result['rel_rms']:.1f} %")
            ax.set_xlim(cs.result["c"].min() - 3, cs.result["c"].max() + 3)
            ax.set_ylabel("MN/m")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        axes[0, 0].set_title(title)
        axes[-1, 0].set_xlabel("chainage (m)")
        fig.tight_layout()
        fig.savefig(path, dpi=100)
        plt.close(fig)
        return
    fig, ax = plt.subplots(figsize=(11, 4))
    first = cases[0]
    ax.plot(first.profile.chainage, first.profile.stiffness / 1e6, "k-", lw=1.4, label="true")
    for cs in cases:
        ax.plot(cs.result["c"], cs.result["k"] / 1e6, ".-", ms=2, lw=0.8, label=cs.name)
    c = first.result["c"]
    ax.set_xlim(c.min() - 3, c.max() + 3)
    ax.set_xlabel("chainage (m)")
    ax.set_ylabel("stiffness (MN/m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def evaluate(quick: bool = False, out: Path = Path("docs"), skip_calibration: bool = False) -> Path:
    from tqdm import tqdm

    base = make_config()
    cases = build_cases(quick, base.track)
    out.mkdir(parents=True, exist_ok=True)
    figs = out / "figures"
    figs.mkdir(exist_ok=True)
    t_all = time.perf_counter()
    done: dict[tuple, dict] = {}
    with tempfile.TemporaryDirectory(prefix="tsma-eval-") as tmp:
        # the fast sleepers runs first: a fault in them shows in minutes, not after the CE runs
        for case in tqdm(sorted(cases, key=lambda c: c.solver != "sleepers"), unit="case", desc="evaluate"):
            key = case.key()
            if key in done:  # the same run serves several studies (e.g. population 100 = seed 0)
                case.result = done[key]
                continue
            try:
                done[key] = run_case(case, Path(tmp), base)
            except Exception as exc:  # one broken case must not cost the others' results
                raise EvaluationError(f"case '{case.study} / {case.name}' ({case.solver}) failed: "
                                      f"{exc.__class__.__name__}: {exc}") from exc
        passes = {} if quick else {odo: passes_study(Path(tmp), base, odo) for odo in ("whole_sleepers", "realistic")}
        calib = {} if skip_calibration else calibration_study(Path(tmp), base, quick)
        pads = {} if quick else pad_study(Path(tmp), base, quick)
        lags = lag_study(Path(tmp), base, quick)
        from .studies import uneven_one_pass

        uneven = uneven_one_pass.run(Path(tmp), quick)
        joint_rows = joint_study(Path(tmp), base, quick)
    from .studies import change_bound, level_bound

    change = change_bound.compute()
    level = level_bound.compute()
    total = time.perf_counter() - t_all
    studies: dict[str, list[Case]] = {}
    for cs in cases:
        studies.setdefault(cs.study, []).append(cs)
    for study, cs in studies.items():
        for solver in ("ce", "sleepers"):
            mine = [c for c in cs if c.solver == solver]
            if mine:
                _plot(mine, figs / f"eval-{study.split()[0]}{'' if solver == 'ce' else '-sleepers'}.png",
                      f"{study} ({solver})")
    md = (_markdown(cases, studies, quick, total) + _passes_markdown(passes) + _calibration_markdown(calib)
          + _pad_markdown(pads) + uneven_one_pass.markdown(uneven) + _joint_markdown(joint_rows)
          + _lag_markdown(lags, base)
          + change_bound.markdown(change) + level_bound.markdown(level))
    path = out / "evaluation.md"
    path.write_text(md)
    print(f"wrote {path} ({len(cases)} cases, {total / 60:.1f} min)")
    return path


def _markdown(cases: list[Case], studies: dict[str, list[Case]], quick: bool, total: float) -> str:
    import os

    lines = ["# Evaluation: the paper's Section 4 studies", "",
             f"Generated by `tsma evaluate{' --quick' if quick else ''}` on this machine "
             f"({os.cpu_count()} cores) in {total / 60:.1f} min. Every case: a drive at 120 km/h simulated on the "
             "full-length beam by the converged reference (`tsma simulate --fidelity reference`: 4 elements per "
             "sleeper bay, Newmark at 0.1 ms, the accelerometer's anti-alias filter, sampled at 1 kHz), written as "
             "a bag, replayed through `tsma replay`'s pipeline with the inference model (2 elements per bay with "
             "the rail's load-point flexibility, two Newmark steps per 1 ms sample, linearised on one), scored "
             "against the truth over the inferred "
             "sleepers. Study 4.0 replays the same truth with the paper's forward model (one plain Hermite "
             "element per bay, Wilson-theta at 1 ms). Each case runs twice: with `--solver ce` (the paper's "
             "template and cross-entropy, elite 10, the restart rule) and with `--solver sleepers` (one "
             "stiffness per sleeper). The sleepers solver has no population and no random seed, so its "
             "population and CE-seed rows repeat one run.", "",
             "| study | case | solver | profile | noise | population | phases | E_RSS (N/m/m) | relative RMS "
             "| inside ±1σ | wall (s) | real-time factor |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for cs in cases:
        r = cs.result
        pop = cs.population if cs.solver == "ce" else "-"
        lines.append(f"| {cs.study} | {cs.name} | {cs.solver} | {cs.profile.name} ({r['length_m']:.0f} m inferred) | "
                     f"{100 * cs.noise:g}% | {pop} | {r['phases']} | {r['e_rss']:,.0f} | "
                     f"{100 * r['rel_rms']:.2f}% | {100 * r['inside_1sigma'] / max(r['k'].size, 1):.0f}% | "
                     f"{r['wall_s']:.0f} | {r['rtf']:.3f} |")

    def of(study: str, solver: str) -> list[Case]:
        return [c for c in studies.get(study, []) if c.solver == solver]

    lines += ["", "## The paper's figures beside ours", "",
              "| figure | paper | here (CE) | here (sleepers) |", "|---|---|---|---|"]
    ideal = {sv: of("4.1 idealised", sv)[0].result for sv in ("ce", "sleepers")}
    field_cases = {sv: of("4.2 field-like", sv) for sv in ("ce", "sleepers")}
    e_field = {sv: np.mean([c.result["e_rss"] for c in cs]) for sv, cs in field_cases.items()}
    lines.append(f"| E_RSS | 52,176 N/m/m (Swedish data, 1.5 km, population 400) | {e_field['ce']:,.0f} N/m/m "
                 f"(field-like, mean of {len(field_cases['ce'])} CE seeds, population 100) | "
                 f"{e_field['sleepers']:,.0f} N/m/m |")
    lines.append(f"| run time, idealised 140 m | 11 h (population 750, Matlab) | {ideal['ce']['wall_s']:.1f} s "
                 f"(population 100) | {ideal['sleepers']['wall_s']:.1f} s |")
    per_km = {sv: np.mean([c.result["wall_s"] / c.result["length_m"] for c in cs]) * 1500 / 3600
              for sv, cs in field_cases.items()}
    lines.append(f"| run time, 1.5 km | 40 h (population 400) | {60 * per_km['ce']:.1f} min | "
                 f"{60 * per_km['sleepers']:.1f} min |")
    lines += ["", "(1.5 km times are extrapolated from the field-like cases.)"]
    for solver, title, targets in (
            ("ce", "Targets of the CE path (issue 13: field-like is reported)",
             {"ideal": 1, "field": 10, "noise10": 12, "loc": 2}),
            ("sleepers", "Targets of the sleepers solver (issue 13)",
             {"ideal": 1, "field": 3, "noise10": 5, "loc": 1})):
        lines += ["", f"## {title}", ""]
        idl = ideal[solver]
        lines.append(f"- idealised-140m, 3% noise: relative RMS {100 * idl['rel_rms']:.2f}% "
                     f"(target <= {targets['ideal']}%).")
        for kind, ch, err, found in idl["features"] + _ideal_features(of("4.1 idealised", solver)[0]):
            lines.append(f"  - {kind} at {ch:.1f} m: located within {err:.0f} sleeper(s), found: {found}")
        fc = field_cases[solver]
        errs = [c.result["rel_rms"] for c in fc]
        runs = {c.key() for c in fc}
        lines.append(f"- field-like, 3% noise ({len(runs)} distinct run(s)): relative RMS "
                     f"{', '.join(f'{100 * e:.2f}%' for e in errs)}; mean {100 * np.mean(errs):.2f}%, spread "
                     f"{100 * (max(errs) - min(errs)):.2f} points (target <= {targets['field']}% each).")
        for c in fc[:1] if solver == "sleepers" else fc:
            for kind, ch, err, found in c.result["features"]:
                who = c.name if solver == "ce" else c.profile.name
                lines.append(f"  - {who}: {kind} at {ch:.1f} m located within {err:.0f} sleeper(s), found: "
                             f"{found} (target within {targets['loc']})")
        others = of("4.2b other field-like profiles", solver)
        if others:
            lines.append("- other field-like profiles, no setting chosen on them, 3% noise: relative RMS "
                         + ", ".join(f"{c.profile.name} {100 * c.result['rel_rms']:.2f}%" for c in others)
                         + f" (target <= {targets['field']}% on field-like profiles).")
        starts = of("4.2c start of the drive", solver)
        if starts:
            e0 = [c for c in fc if c.seed == 0][0].result["rel_rms"]
            es = [c.result["rel_rms"] for c in starts]
            lines.append(f"- field-like-7 (CE seed 0) started at +0 m and {', '.join(c.name[6:] for c in starts)}: "
                         f"relative RMS {100 * e0:.2f}%, {', '.join(f'{100 * e:.2f}%' for e in es)}; "
                         f"{sum(e <= targets['field'] / 100 for e in [e0] + es)} of {len(es) + 1} within the "
                         f"{targets['field']}% target.")
        veh = of("4.6 vehicle", solver)
        if veh:
            lines.append("- a bogie (wheelbase 2.5 m) as the truth, 3% noise (study 4.6): "
                         + "; ".join(f"{c.name} {100 * c.result['rel_rms']:.2f}% (features "
                                     + ", ".join(f"{e:.0f}" for _, _, e, _ in c.result["features"])
                                     + f" sleepers off; RTF {c.result['rtf']:.2f})" for c in veh) + ".")
        layers = of("4.9 two-layer track", solver)
        if layers:
            lines.append("- the two-layer track (study 4.9; pad 600 MN/m, sleeper 300 kg, target <= "
                         f"{3 if solver == 'sleepers' else 12}% with the right pad): "
                         + "; ".join(f"{c.name.split(', ', 1)[1]} {100 * c.result['rel_rms']:.2f}% "
                                     f"(±1σ {100 * c.result['inside_1sigma'] / max(c.result['k'].size, 1):.0f}%)"
                                     for c in layers) + ".")
        paper = of("4.0 the paper's forward model", solver)
        if paper:
            lines.append("- the paper's forward model on the same converged truth: relative RMS "
                         + ", ".join(f"{c.profile.name} {100 * c.result['rel_rms']:.2f}%" for c in paper) + ".")
        motion = of("4.1b recording begins in motion", solver)
        if motion:
            lines.append("- recording begins in motion (1.5 m into the drive), 3% noise: relative RMS "
                         + ", ".join(f"{c.name} {100 * c.result['rel_rms']:.2f}%" for c in motion) + ".")
        noise10 = [c for c in of("4.4 noise", solver) if c.noise == 0.10]
        if noise10:
            lines.append(f"- 10% noise: relative RMS {100 * noise10[0].result['rel_rms']:.2f}% "
                         f"(target <= {targets['noise10']}%).")
        unc = [c for c in of("4.5 vehicle uncertainty", solver) if c.vehicle_uncertainty == 0.06]
        if unc:
            e6 = [c.result["rel_rms"] for c in unc]
            lines.append(f"- 6% vehicle property uncertainty: relative RMS mean {100 * np.mean(e6):.2f}%, "
                         f"std {100 * np.std(e6):.2f}% over {len(e6)} repeats.")
        if solver == "sleepers":
            # the paper's forward model (study 4.0) is there to be wrong: its σ knows nothing of that
            # nor are study 4.9's wrong pad and wrong track model
            distinct = {c.key(): c for c in cases if c.solver == "sleepers"
                        and not c.study.startswith("4.0") and not (c.study.startswith("4.9") and c.settings)
                        }.values()
            inside = sum(c.result["inside_1sigma"] for c in distinct)
            n = sum(c.result["k"].size for c in distinct)
            right = [c for c in distinct if c.vehicle_uncertainty == 0]
            wrong = [c for c in distinct if c.vehicle_uncertainty > 0]

            def share(group: list[Case]) -> str:
                m = sum(c.result["k"].size for c in group)
                return f"{100 * sum(c.result['inside_1sigma'] for c in group) / max(m, 1):.0f}%"

            lines.append(f"- uncertainty calibration: {100 * inside / n:.0f}% of {n} true values inside the published "
                         f"±1σ over {len(distinct)} distinct runs with the default model (target 55-80%): "
                         f"{share(right)} on the "
                         f"{len(right)} runs whose vehicle is right, {share(wrong)} on the {len(wrong)} runs under "
                         "vehicle-property uncertainty. The published σ combines the Gauss-Newton posterior times "
                         "`sleepers.std_inflation` (fitted on two held-out profiles) and the linearised effects of "
                         f"a {100 * base_cfg_sleepers(cases).vehicle_uncertainty:g}% error in every vehicle property "
                         f"(`sleepers.vehicle_uncertainty`) and of a {100 * base_cfg_sleepers(cases).model_error:g}% "
                         "error in the model's sleeper-passing ripple (`sleepers.model_error`), chained along the "
                         "line (docs/method.md).")
            rtf = [c.result["rtf"] for c in distinct]
            lines.append(f"- real-time factor at 120 km/h: {min(rtf):.2f}-{max(rtf):.2f} (target >= 1; "
                         "benchmarks/bench_realtime.py measures it without other load).")
    lines += ["", "## Figures", ""]
    for study in studies:
        for suffix, solver in (("", "ce"), ("-sleepers", "sleepers")):
            if of(study, solver):
                lines.append(f"![{study} ({solver})](figures/eval-{study.split()[0]}{suffix}.png)")
                lines.append("")
    return "\n".join(lines) + "\n"


def _passes_markdown(passes: dict) -> str:
    if not passes:
        return ""
    lines = ["", "## Study 4.7: passes fused in the track map (issue 16)", "",
             "Six passes of field-like-7 (75 m) at 100-140 km/h, 3% noise, truth from the reference fidelity, "
             "the sleepers solver, in two epochs 60 days apart (three passes each); in the second epoch a new 35% "
             "loss over three sleepers at 40.0 m. Then eight passes of the unchanged track, fused 1, 2, 4 and 8 at "
             "a time. Each pass has its own odometry error: whole sleepers of offset only, or the issue's (offsets "
             "up to ±3 m, scale errors up to ±0.5%).", "",
             "| odometry | single passes (epoch 1) | epoch 1 fused | alignment error, sleepers (fused?) | change "
             "alerts | 1 / 2 / 4 / 8 passes fused |", "|---|---|---|---|---|---|"]
    for odo, r in passes.items():
        single = ", ".join(f"{100 * e:.2f}%" for e in r["single"])
        al = ", ".join(f"{e:.2f} ({'yes' if ok else 'no'})" for _, e, _, ok in r["align"])
        alerts = "; ".join(f"{k} at {c:.2f} m, {100 * f:+.0f}%, z {z:.1f}" for k, c, f, z in r["alerts"]) or "none"
        count = " / ".join(f"{100 * r['by_count'][n]:.2f}%" for n in (1, 2, 4, 8))
        lines.append(f"| {odo.replace('_', ' ')} | {single} | {100 * r['fused_epoch1']:.2f}% | {al} | {alerts} | "
                     f"{count} |")
    lines += ["", "The smallest loss 4 passes per window detect (4 passes of the unchanged track, then 4 with a loss "
              "over three sleepers at 40.0 m; an alert needs |z| >= 4 and a change of at least 15 %):", "",
              "| odometry | " + " | ".join(f"loss {100 * d:g}%" for d in next(iter(passes.values()))["detect"])
              + " |", "|---|" + "---|" * len(next(iter(passes.values()))["detect"])]
    for odo, r in passes.items():
        cells = []
        for _d, (hit, others) in r["detect"].items():
            txt = (f"found at {hit[1]:.2f} m, {100 * hit[2]:+.0f}%, z {hit[3]:.1f}" if hit else "not found")
            if others:
                txt += "; also " + ", ".join(f"{k} at {c:.1f} m" for k, c, _, _ in others)
            cells.append(txt)
        lines.append(f"| {odo.replace('_', ' ')} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _ideal_features(case: Case) -> list[tuple[str, float, float, bool]]:
    """The idealised profile's stiff zone, located by the maximum instead of the minimum."""
    r = case.result
    out = []
    for f in case.profile.features:
        if f.kind != "stiff_zone":
            continue
        near = np.abs(r["c"] - f.chainage_m) <= 6 * case.profile.sleeper_spacing
        j = np.flatnonzero(near)[np.argmax(r["k"][near])]
        out.append((f.kind, f.chainage_m, abs(r["c"][j] - f.chainage_m) / case.profile.sleeper_spacing, True))
    return out


# -- study 4.11: many passes, the joint solve (issue 26) -----------------------------------------

# The linearised bound filed with issue 26 (one 22 m window, the low spectrum x0.5, 1.4e-3 m/s^2):
# relative error per 3 sleepers
JOINT_BOUND = {"one": 0.30, "same": 0.27, "two loads": 0.052, "two loads, 10 %": 0.079, "six": 0.016}
JOINT_SPEEDS = (100.0, 140.0, 116.0, 124.0, 108.0, 132.0, 104.0, 136.0, 120.0)
JOINT_LOADS = (-0.08, 0.30, 0.05, 0.20, -0.02, 0.12, 0.25, -0.05, 0.10)


def joint_study(work: Path, base_cfg: Config, quick: bool = False) -> list[dict]:
    """Study 4.11 (issue 26): passes over one uneven track solved jointly, as a user runs them
    (`tsma batch` into a map, then `tsma map solve`). Field-like-7 (75 m), the low spectrum at half
    its amplitude, converged truth, an accelerometer floor of 2e-3 m/s^2 RMS, carriage loads -8 to
    +30 % not given, odometry offsets up to 1.3 m and scale errors up to 0.2 %. Cases: one pass;
    two of one load and speed; two loads; epoch 1 (six passes) and epoch 2 (three more after a new
    35 % loss over 3 sleepers, its alerts); on smooth rail four passes, the fusion against the solve.
    Scored against the truth's frame."""
    from .trackmap import batch, service
    from .trackmap import solve as jsolve
    from .trackmap.store import MapStore

    prof = profiles.field_like(base_cfg.track, length_m=75.0, seed=7)
    level = irr_generate(prof)
    rng = np.random.default_rng(5)
    offs, scales = rng.uniform(-1.3, 1.3, 9), 1.0 + rng.uniform(-0.002, 0.002, 9)
    c_loss = float(prof.chainage[int(0.6 * prof.n_sleepers)])
    k2 = prof.stiffness.copy()
    k2[np.abs(prof.chainage - c_loss) <= 1.01 * prof.sleeper_spacing] *= 0.65
    prof2 = dataclasses.replace(prof, stiffness=k2)
    day = 86_400 * 10**9

    def bag(i: int, p, smooth: bool = False, load: float | None = None, speed: float | None = None) -> Path:
        ld = JOINT_LOADS[i] if load is None else load
        cfg = base_cfg.replace(vehicle={"mc": base_cfg.vehicle.mc * (1.0 + ld)})
        d = synthetic.simulate_drive(p, cfg, JOINT_SPEEDS[i] if speed is None else speed, 0.0, 100 + i,
                                     irregularity=None if smooth else level, noise_abs=2e-3)
        out = work / f"joint-{'smooth' if smooth else 'uneven'}-{i}-{ld:+.2f}-{p is prof2}"
        if out.exists():  # the same pass serves several cases
            return out
        t0 = synthetic.T0_NS + i * day + (40 * day if i >= 6 else 0)
        synthetic.write_bag(d, p, out, base_cfg.integrator.dt, t0_ns=int(t0), odometry=(float(offs[i]),
                                                                                     float(scales[i])))
        return out

    def run(name: str, bags: list[Path], truth_k: np.ndarray, db: Path, bound: str, since: str | None = None,
            smooth: bool = False) -> dict:
        t = time.perf_counter()
        res, _ = batch.run([str(b) for b in bags], str(db), "T", workers=2, progress=False)
        t_batch = time.perf_counter() - t
        store = MapStore(db)
        fused = None
        if smooth:
            f = service.fused(store, "T", prof.sleeper_spacing)
            ok = f.passes > 0
            fused = _profile_scores(f.chainage[ok], f.stiffness[ok], f.stddev[ok], prof.chainage, truth_k)
        t = time.perf_counter()
        ms = jsolve.solve_map(store, "T", since=since, workers=2, max_iterations=jsolve.MAX_ITERATIONS)
        t_solve = time.perf_counter() - t
        rows = store.solution_rows(ms.solution_id)
        geo = store.solution_geometry(ms.solution_id)
        alerts = service.refresh_alerts(store, "T", prof.sleeper_spacing)
        store.close()
        row = {"name": name, "passes": len(ms.used), "bound": JOINT_BOUND.get(bound, float("nan")),
               "batch_s": t_batch, "solve_s": t_solve, "loads": [p["load"] for p in ms.summary["passes"]],
               "load_sd": [p["load_sd"] for p in ms.summary["passes"]], "fused": fused,
               **_profile_scores(rows[:, 0], rows[:, 1], rows[:, 2], prof.chainage, truth_k)}
        if not smooth and geo.shape[0] > 40:

            tl = np.interp(geo[:, 0], level.chainage, level.level)
            inner = np.zeros(geo.shape[0], bool)
            inner[12:-12] = True  # 3 m at each end: the band-pass's edges
            row.update(_level_scores(geo[:, 0], geo[:, 1], tl, inner))
        real = [f.chainage_m for f in prof.features if f.size < 0]
        row["spots"] = [(a["chainage_m"], a["kind"]) for a in alerts]
        row["real_features"] = real
        return row

    rows = []
    rows.append(run("one pass", [bag(0, prof)], prof.stiffness, work / "j1.sqlite", "one"))
    same = [bag(0, prof), bag(1, prof, load=JOINT_LOADS[0], speed=JOINT_SPEEDS[0])]
    rows.append(run("two, one load and speed", same, prof.stiffness, work / "j2s.sqlite", "same"))
    rows.append(run("two loads (-8, +30 %)", [bag(0, prof), bag(1, prof)], prof.stiffness, work / "j2.sqlite",
                    "two loads, 10 %"))
    if not quick:
        db = work / "j6.sqlite"
        e1 = run("epoch 1: six passes", [bag(i, prof) for i in range(6)], prof.stiffness, db, "six")
        rows.append(e1)
        since = service.utc(synthetic.T0_NS + 30 * day)
        e2 = run("epoch 2: three passes after a new loss", [bag(i, prof2) for i in range(6, 9)], k2, db, "",
                 since=since)
        e2["loss_at"] = c_loss
        rows.append(e2)
        rows.append(run("smooth rail: four passes", [bag(i, prof, smooth=True) for i in range(4)], prof.stiffness,
                        work / "js.sqlite", "", smooth=True))
    return rows


def irr_generate(prof):
    from .model import irregularity as irr

    return irr.generate("low", float(prof.chainage[0]) - 4.0, float(prof.chainage[-1]) + 4.0, seed=1, scale=0.5)


def _level_scores(c: np.ndarray, level: np.ndarray, truth: np.ndarray, inner: np.ndarray) -> dict:
    """A level against the truth in EN 13848's D1 band, over ``inner``: correlation, error std over
    the truth's, the truth's std (mm)."""
    from .model import irregularity as irr

    eb, tb = (irr.band_passed(irr.Irregularity(c, y)) for y in (level, truth))
    return {"corr": float(np.corrcoef(eb[inner], tb[inner])[0, 1]),
            "err": float(np.std(eb[inner] - tb[inner]) / np.std(tb[inner])), "d1_mm": 1e3 * float(np.std(tb[inner]))}


def _profile_scores(c: np.ndarray, k: np.ndarray, sd: np.ndarray, tc: np.ndarray, tk: np.ndarray) -> dict:
    """A profile against the truth (tc, tk): relative RMS per sleeper and as 3-sleeper means, the
    sigma's +-1 and +-2 coverage, its median relative size."""
    kt = np.interp(c, tc, tk)
    m3 = np.ones(3) / 3.0
    return {"rel": metrics.relative_rms(kt, k),
            "rel3": metrics.relative_rms(np.convolve(kt, m3, "valid"), np.convolve(k, m3, "valid")),
            "cov1": float(np.mean(np.abs(k - kt) <= sd)), "cov2": float(np.mean(np.abs(k - kt) <= 2 * sd)),
            "sd": float(np.median(sd / k)), "sleepers": int(c.size)}


def _joint_markdown(rows: list[dict]) -> str:
    if not rows:
        return ""
    lines = ["", "## Study 4.11: uneven rail, many passes, the joint solve (issue 26)", "",
             "Field-like-7 (75 m), the low spectrum ×0.5 (seed 1), converged truth, accelerometer noise 2e-3 m/s² "
             "RMS, 100-140 km/h, carriage loads -8 to +30 % not given to the product, odometry offsets up to 1.3 m "
             "and scale errors up to 0.2 %; `tsma batch` then `tsma map solve` on 2 workers, scored against the "
             "truth's frame. The bound is the linearised one filed with the issue (per 3 sleepers; its loads known "
             "to 10 % where it says so). docs/joint.md has the method.", "",
             "| case | passes | per sleeper | 3-sleeper means | bound | ±1σ | ±2σ | median σ | loads (est.) | "
             "level D1 corr / err | batch + solve |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        loads = ", ".join(f"{100 * v:+.0f}" for v in r["loads"]) + " %"
        geo = f"{r['corr']:.2f} / {r['err']:.2f}" if "corr" in r else "–"
        b = f"{100 * r['bound']:.1f} %" if np.isfinite(r["bound"]) else "–"
        lines.append(f"| {r['name']} | {r['passes']} | {100 * r['rel']:.2f} % | {100 * r['rel3']:.2f} % | {b} | "
                     f"{100 * r['cov1']:.0f} % | {100 * r['cov2']:.0f} % | {100 * r['sd']:.1f} % | {loads} | {geo} | "
                     f"{r['batch_s']:.0f} + {r['solve_s']:.0f} s |")
    lines.append("")
    for r in rows:
        if r.get("fused") is not None:
            f = r["fused"]
            lines.append(f"- {r['name']}: the fusion of the per-pass profiles {100 * f['rel']:.2f} % per sleeper "
                         f"({100 * f['rel3']:.2f} % as 3-sleeper means, ±1σ {100 * f['cov1']:.0f} %), the joint "
                         f"solve {100 * r['rel']:.2f} % ({100 * r['rel3']:.2f} %, ±1σ {100 * r['cov1']:.0f} %). "
                         "The passes' loads differ (-8 to +30 %), which the per-pass solver takes for nominal.")
        if "loss_at" in r:
            al = ", ".join(f"{kind} at {c:.3f} m" for c, kind in r["spots"]) or "none"
            lines.append(f"- {r['name']}: the new loss is at {r['loss_at']:.3f} m (±1 sleeper); the map's alerts: "
                         f"{al}.")
        elif r["name"].startswith("epoch 1"):
            al = ", ".join(f"{kind} at {c:.3f} m" for c, kind in r["spots"]) or "none"
            real = ", ".join(f"{c:.2f} m" for c in r["real_features"])
            lines.append(f"- {r['name']}: alerts {al}; the profile's soft spots and hanging sleepers are at {real}.")
    return "\n".join(lines) + "\n"


def evaluate_joint(out: Path = Path("docs"), quick: bool = False) -> Path:
    """Study 4.11 alone, its section of docs/evaluation.md replaced (the other studies take 40 min)."""
    base = make_config()
    with tempfile.TemporaryDirectory(prefix="tsma-eval-joint-") as tmp:
        rows = joint_study(Path(tmp), base, quick)
    path = _replace_section(out / "evaluation.md", "## Study 4.11", _joint_markdown(rows), "\n## 4.12")
    print(f"wrote study 4.11 into {path}")
    return path


def _evaluate_study(study: str, module, out: Path) -> Path:
    """One study module's (its ``run(work)`` and ``markdown(rows)``) section of docs/evaluation.md
    replaced."""
    with tempfile.TemporaryDirectory(prefix=f"tsma-eval-{study}-") as tmp:
        rows = module.run(Path(tmp))
    path = _replace_section(out / "evaluation.md", f"## Study {study}", module.markdown(rows), None)
    print(f"wrote study {study} into {path}")
    return path


def evaluate_uneven(out: Path = Path("docs")) -> Path:
    """Study 4.10 alone (studies/uneven_one_pass.py)."""
    from .studies import uneven_one_pass

    return _evaluate_study("4.10", uneven_one_pass, out)


def evaluate_run_support(out: Path = Path("docs")) -> Path:
    """Study 4.14 alone (studies/run_support.py)."""
    from .studies import run_support

    return _evaluate_study("4.14", run_support, out)


def evaluate_level_passes(out: Path = Path("docs")) -> Path:
    """Study 4.13 alone (studies/level_passes.py)."""
    from .studies import level_passes

    return _evaluate_study("4.13", level_passes, out)


def _replace_section(path: Path, head: str, md: str, before: str | None) -> Path:
    """docs/evaluation.md with the section that starts with ``head`` replaced by ``md`` (or put
    before the section ``before``, or at the end)."""
    text = path.read_text() if path.exists() else ""
    if head in text:
        a = text.index(head)
        b = text.find("\n## ", a + len(head))
        text = text[:a].rstrip("\n") + "\n" + md + (text[b:] if b >= 0 else "")
    else:
        i = text.find(before) if before else -1
        text = (text[:i] + "\n" + md + text[i:]) if i >= 0 else text.rstrip("\n") + "\n" + md
    path.write_text(text)
    return path
