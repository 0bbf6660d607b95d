"""Real-time factor of `tsma replay` at 80, 120 and 160 km/h, for the ce, lsq and sleepers solvers.

``ce`` is the default CE, its population scored on the linearised model (ce.surrogate);
``ce-direct`` is the same CE with every candidate simulated (ce.surrogate false), run in the same
process as the reference the speed-up is measured against.

RTF = track length inferred / wall time / train speed (>= 1 keeps up with the train). Each drive
is the first 52 m of idealised-140m (its first soft spot included), 3 % noise, simulated here; the
replay uses its defaults (CE: population 100, elite 10, the restart rule). Also prints a profile of
one CE phase and of one sleepers replay: where the time goes. The sleepers solver also runs over
field-like-7 (75 m), the profile its accuracy targets are set on.
``map`` is the sleepers solver with a track map's prior (issue 34): field-like-7 on uneven rail
(the low spectrum x0.5, converged truth, 2e-3 m/s^2 noise), each phase checked against a map that
knows the track (the truth's support, 5 % sigma, and level; inference/map_check.py).
With ``--vehicle bogie`` the drives and the inference are the full bogie (wheelbase 2.5 m, the
accelerometer at the frame centre: study 4.6's).
Run: .venv/bin/python benchmarks/bench_realtime.py [--quick] [--repeat 3] [--solvers ce,ce-direct,lsq,sleepers,map]
     [--vehicle half_bogie|bogie]
"""

from __future__ import annotations

import cProfile
import io
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from tsma_ros import evaluation, profiles, synthetic
from tsma_ros.config import make_config
from tsma_ros.replay import replay
from tsma_ros.trackmap.prior import MapPrior

VEHICLE = {"half_bogie": {}, "bogie": {"vehicle": {"model": "bogie", "wheelbase": 2.5, "sensor_x": 0.0}}}


def vehicle_arg() -> str:
    v = sys.argv[sys.argv.index("--vehicle") + 1] if "--vehicle" in sys.argv else "half_bogie"
    if v not in VEHICLE:
        raise SystemExit(f"--vehicle must be one of {', '.join(VEHICLE)}")
    return v


def drive(tmp: Path, speed_kmh: float, field: bool = False, uneven: bool = False) -> Path:
    cfg = make_config(VEHICLE[vehicle_arg()])
    if uneven:  # and the map that knows it: the truth's support (5 % sigma) and level
        prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
        level = evaluation.irr_generate(prof)
        d = synthetic.simulate_drive(prof, cfg, speed_kmh, 0.0, 0, irregularity=level, noise_abs=2e-3)
        nodes = np.arange(level.chainage[0], level.chainage[-1], cfg.track.sleeper_spacing / 10)
        MapPrior("T", 1, "2026-12-01T00:00:00+00:00", 6, prof.chainage, np.log(prof.stiffness),
                 np.full(prof.n_sleepers, 0.05), nodes, np.interp(nodes, level.chainage, level.level),
                 np.full(nodes.size, 1e-4), cfg.track.sleeper_spacing).save(tmp / "route.npz")
        bag = tmp / f"drive-{speed_kmh:.0f}-uneven"
        synthetic.write_bag(d, prof, bag, cfg.integrator.dt)
        return bag
    if field:
        prof = profiles.field_like(cfg.track, length_m=75.0, seed=7)
        d = synthetic.simulate_drive(prof, cfg, speed_kmh, 0.03, 0)
    else:
        prof = profiles.idealised_140m(cfg.track)
        d = synthetic.simulate_drive(prof, cfg, speed_kmh, 0.03, 0, end_m=52.0)
    bag = tmp / f"drive-{speed_kmh:.0f}{'-field' if field else ''}"
    synthetic.write_bag(d, prof, bag, cfg.integrator.dt)
    return bag


def main() -> None:
    quick = "--quick" in sys.argv
    repeat = int(sys.argv[sys.argv.index("--repeat") + 1]) if "--repeat" in sys.argv else 3
    solvers = ["ce", "ce-direct", "lsq", "sleepers", "map"]
    if "--solvers" in sys.argv:
        solvers = sys.argv[sys.argv.index("--solvers") + 1].split(",")
    cfg = make_config(VEHICLE[vehicle_arg()])
    print(f"machine: {os.cpu_count()} cores; vehicle {vehicle_arg()}")
    speeds = [120.0] if quick else [80.0, 120.0, 160.0]
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = []
        # ce-direct is the reference: the same CE with every candidate simulated, as the paper does
        runs = [(sv, v, False) for sv in solvers if sv != "map" for v in speeds]
        runs += [(sv, v, True) for sv in solvers if sv in ("ce", "sleepers", "lsq", "map") for v in speeds]
        bags = {}
        for label, v, field in runs:
                solver = {"ce-direct": "ce", "map": "sleepers"}.get(label, label)
                # the train's path: the phases (the run's support, offline, is not the train's time)
                run_cfg = cfg.replace(ce={"surrogate": label != "ce-direct"}, sleepers={"smoother": "phase"})
                key = (v, field, label == "map")
                if key not in bags:
                    bags[key] = drive(tmp, v, field, uneven=label == "map")
                # the same replay several times (this VM's speed wanders by up to 2x between runs):
                # the median is the figure, the slowest is the worst case a train would see
                rtfs, walls = [], []
                for r in range(1 if label == "ce-direct" else repeat):
                    out = tmp / f"out-{label}-{v:.0f}{'-field' if field else ''}-{r}"
                    t0 = time.perf_counter()
                    s = replay(bags[key], out, run_cfg, solver=solver, progress=False,
                               map_prior=tmp / "route.npz" if label == "map" else None)
                    walls.append(time.perf_counter() - t0)
                    rtfs.append(s.rtf)
                per_phase = s.wall_s / max(s.phases, 1)
                budget = cfg.phases.kept * cfg.track.sleeper_spacing / (v / 3.6)
                name = ("uneven-7" if label == "map" else "field-like-7") if field else "idealised"
                rows.append((label, name, v, s.sleepers, s.track_m,
                             float(np.median(walls)), per_phase, budget, float(np.median(rtfs)), min(rtfs), s.rel_rms))
        print(f"RTF: median of {repeat} replays (ce-direct: 1), and the slowest of them")
        print(f"{'solver':9} {'drive':12} {'km/h':>5} {'sleepers':>8} {'m':>6} {'wall s':>7} {'s/phase':>8} "
              f"{'budget s':>8} {'RTF':>6} {'slowest':>7} {'rel RMS':>8}")
        for solver, name, v, n, m, wall, pp, budget, rtf, rtf_min, rel in rows:
            print(f"{solver:9} {name:12} {v:5.0f} {n:8d} {m:6.1f} {wall:7.1f} {pp:8.3f} {budget:8.3f} {rtf:6.3f} "
                  f"{rtf_min:7.3f} {100 * rel:7.2f}%")
        ref = {(r[1], r[2]): r for r in rows if r[0] == "ce-direct"}
        for r in rows:
            if r[0] == "ce" and (r[1], r[2]) in ref:
                d = ref[(r[1], r[2])]
                print(f"ce (surrogate) against ce-direct, {r[1]} at {r[2]:.0f} km/h: {d[5] / r[5]:.1f}x faster, "
                      f"relative RMS {100 * r[10]:.2f}% against {100 * d[10]:.2f}%")
        if "sleepers" in solvers:
            _profile(tmp, drive(tmp, 120.0, True), cfg, "sleepers")
        if "ce" not in solvers:
            return
        # where the time of one CE phase goes
        bag = drive(tmp, 120.0)
        _profile(tmp, bag, cfg, "ce")


def _profile(tmp: Path, bag: Path, cfg, solver: str) -> None:
    prof = cProfile.Profile()
    prof.enable()
    replay(bag, tmp / f"prof-{solver}", cfg.replace(sleepers={"smoother": "phase"}), solver=solver, progress=False)
    prof.disable()
    buf = io.StringIO()
    st = pstats.Stats(prof, stream=buf).sort_stats("tottime")
    total = sum(v[2] for v in st.stats.values())
    kernel = sum(v[2] for k, v in st.stats.items() if "run_batch" in k[2] or "run_one" in k[2])
    print(f"profile of a {solver} replay at 120 km/h: {100 * kernel / total:.0f}% of the time in the compiled "
          f"kernel, {100 * (1 - kernel / total):.0f}% in Python and numpy around it")
    st.print_stats(8)
    print("\n".join(buf.getvalue().splitlines()[:30]))


if __name__ == "__main__":
    main()
