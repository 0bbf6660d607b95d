"""Issue 34: the map as a train's prior, on study 4.11's track (benchmarks/map_case.py).

Epoch 1's six passes are solved from scratch into the map (`tsma batch`, `tsma map solve`), its
prior exported (`tsma map export --prior`), and each later pass replayed against it alone
(`tsma replay --solver sleepers --map-prior`, the node's pipeline): three over the unchanged track,
three after a new 35 % loss over 3 sleepers. Prints, per pass: its change alerts against where the
loss is, its per-sleeper stiffness against the truth beside the map's own error, its +-1 sigma
coverage, and its real-time factor.

With ``--live`` every pass also goes through the node itself: `tsma_node` in its own process (its
own ROS_DOMAIN_ID), the bag played to it in real time by `tsma play`. Epoch 1's six passes are
recorded by the node's ``pass_spool``, taken in by `tsma map ingest` into a second map and solved
there, to compare with the batch path's solution; the later passes run with ``map_prior`` exported from that map,
and their alerts.csv and profile.csv are scored as the replay's are.

Run: .venv/bin/python benchmarks/bench_map_prior.py [--work DIR] [--live]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from map_case import LATER, build

from tsma_ros import evaluation, synthetic
from tsma_ros.config import make_config
from tsma_ros.replay import replay

BIN = Path(sys.executable).parent


def run_node(bag: Path, out: Path, params: dict[str, str], domain: int) -> float:
    """The bag through `tsma_node` live: the node started, the bag played in real time, the node
    stopped once its phases.csv stops growing; returns the wall time from the play's start."""
    shutil.rmtree(out, ignore_errors=True)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED="1")
    args = [str(BIN / "tsma_node"), "--ros-args", "-p", f"output_dir:={out}", "-p", "solver:=sleepers"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    node = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        log, end = "", time.monotonic() + 120
        os.set_blocking(node.stdout.fileno(), False)
        while "listening on" not in log and time.monotonic() < end and node.poll() is None:
            line = node.stdout.readline()
            log += line
            if not line:
                time.sleep(0.05)
        if "listening on" not in log:
            raise SystemExit(f"tsma_node did not start: {log}")
        t0 = time.monotonic()
        subprocess.run([str(BIN / "tsma"), "play", str(bag)], env=env, check=True, capture_output=True)
        rows, still = -1, 0
        while still < 6:
            time.sleep(0.5)
            n = len((out / "phases.csv").read_text().splitlines()) if (out / "phases.csv").exists() else 0
            still = still + 1 if n == rows else 0
            rows = n
        return time.monotonic() - t0
    finally:
        node.send_signal(signal.SIGINT)
        node.wait(timeout=60)


def scored(out: Path, case, j: int, map_rel: float) -> str:
    """A pass's outputs against the truth: per sleeper, +-1 sigma, its alerts."""
    lost = LATER[j][4]
    off, sc = case.odometry[j]
    truth = case.prof2 if lost else case.prof
    p = np.genfromtxt(out / "profile.csv", delimiter=",", skip_header=1, ndmin=2)
    ok = np.isfinite(p[:, 1])
    c_truth = p[ok, 0] * sc + off
    inside = (c_truth > truth.chainage[2]) & (c_truth < truth.chainage[-3])
    s = evaluation._profile_scores(c_truth[inside], p[ok, 1][inside], p[ok, 2][inside], truth.chainage,
                                   truth.stiffness)
    a = np.genfromtxt(out / "alerts.csv", delimiter=",", skip_header=1, ndmin=2) if (
        len((out / "alerts.csv").read_text().splitlines()) > 1) else np.zeros((0, 4))
    alerts = [f"{r[0]:.2f} m ({100 * r[2]:+.0f} %, z {r[3]:+.1f})" for r in a]
    # the loaded level (geometry.csv) against the truth's under this pass's load, in D1
    g = np.genfromtxt(out / "geometry.csv", delimiter=",", skip_header=1, ndmin=2)
    gc = g[:, 0] * sc + off
    cfg = make_config()
    cfg = cfg.replace(vehicle={"mc": cfg.vehicle.mc * (1.0 + LATER[j][0])})
    truth_level = synthetic.loaded_level(truth, cfg, evaluation.irr_generate(case.prof), gc)
    inner = (gc > gc[0] + 3.0) & (gc < gc[-1] - 3.0)
    lv = evaluation._level_scores(gc, g[:, 1], truth_level, inner)
    return (f"{100 * s['rel']:.2f} % per sleeper ({s['rel'] / map_rel:.2f}x the map's), +-1 sigma "
            f"{100 * s['cov1']:.0f} %; level D1 corr {lv['corr']:.3f}, error {lv['err']:.2f} of the truth's; "
            f"alerts: {', '.join(alerts) or 'none'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", default="/tmp/tsma-bench-map-prior")
    ap.add_argument("--only", type=int, nargs="*", help="replay only these later passes (0-5)")
    ap.add_argument("--live", action="store_true", help="also through tsma_node, live (see above)")
    ap.add_argument("--track-seed", type=int, default=7, help="the field-like profile (7: study 4.11's)")
    args = ap.parse_args()
    from tsma_ros.trackmap import batch, prior
    from tsma_ros.trackmap import solve as jsolve
    from tsma_ros.trackmap.store import MapStore

    case = build(Path(args.work), args.track_seed)
    prof = case.prof
    db = case.work / "map.sqlite"
    route = case.work / "route.npz"
    if not route.exists():
        for f in case.work.glob("map.sqlite*"):
            f.unlink()
        t = time.perf_counter()
        batch.run([str(b) for b in case.first], str(db), "T", workers=2, progress=False)
        t_b = time.perf_counter() - t
        store = MapStore(db)
        t = time.perf_counter()
        jsolve.solve_map(store, "T", workers=2)
        print(f"epoch 1, six passes: batch {t_b:.0f} s + solve {time.perf_counter() - t:.0f} s", flush=True)
        prior.export(store, "T", prof.sleeper_spacing).save(route)
        store.close()
    mp = prior.load(route)
    own = evaluation._profile_scores(mp.sleeper_chainage_m, np.exp(mp.ln_k), np.exp(mp.ln_k) * mp.ln_k_std,
                                     prof.chainage, prof.stiffness)
    print(f"the map (six passes): {100 * own['rel']:.2f} % per sleeper, +-1 sigma {100 * own['cov1']:.0f} %; "
          f"median sigma {100 * own['sd']:.2f} %; the loss's middle sleeper at {case.c_loss:.2f} m", flush=True)
    cfg = make_config()
    for j, bag in enumerate(case.later):
        if args.only and j not in args.only:
            continue
        load, speed, _, _, lost = LATER[j]
        out = case.work / f"replay-{j}"
        shutil.rmtree(out, ignore_errors=True)
        s = replay(bag, out, cfg, solver="sleepers", map_prior=route, progress=False)
        print(f"pass {j} ({'after the loss' if lost else 'unchanged'}, load {100 * load:+.0f} %, {speed:.0f} km/h), "
              f"replayed: {scored(out, case, j, own['rel'])}; RTF {s.rtf:.2f}", flush=True)
    if args.live:
        live(case, own["rel"])


def live(case, map_rel: float) -> None:
    from tsma_ros.cli import main as tsma
    from tsma_ros.trackmap.store import MapStore

    domain = 120 + os.getpid() % 60
    cfg = make_config()
    phase_m = cfg.phases.kept * cfg.track.sleeper_spacing
    spool = case.work / "spool"
    shutil.rmtree(spool, ignore_errors=True)
    for i, bag in enumerate(case.first):
        wall = run_node(bag, case.work / f"live-e1-{i}", {"pass_spool": str(spool)}, domain)
        print(f"epoch 1 pass {i} through the node: {wall:.1f} s from the play's start", flush=True)
    db2 = case.work / "map-spool.sqlite"
    for f in case.work.glob("map-spool.sqlite*"):
        f.unlink()
    assert tsma(["map", "ingest", str(spool), "--map", str(db2), "--track-id", "T"]) == 0
    assert tsma(["map", "solve", str(db2), "--track-id", "T"]) == 0
    a, b = MapStore(case.work / "map.sqlite"), MapStore(db2)
    ra = a.solution_rows(int(a.solutions("T")[-1]["id"]))
    rb = b.solution_rows(int(b.solutions("T")[-1]["id"]))
    n = min(ra.shape[0], rb.shape[0])
    d = np.abs(rb[:n, 1] / ra[:n, 1] - 1.0)
    print(f"the node's spool + map ingest against tsma batch, the same six passes solved: {ra.shape[0]} and "
          f"{rb.shape[0]} sleepers, chainage equal: {bool(np.allclose(ra[:n, 0], rb[:n, 0]))}; stiffness differs "
          f"by {100 * float(np.max(d)):.4f} % at most, {100 * float(np.sqrt(np.mean(d**2))):.4f} % RMS", flush=True)
    # the trains' map: the one their own spools made
    route2 = case.work / "route-spool.npz"
    assert tsma(["map", "export", str(db2), "--track-id", "T", "--prior", "--out", str(route2)]) == 0
    a.close()
    b.close()
    for j, bag in enumerate(case.later):
        out = case.work / f"live-{j}"
        run_node(bag, out, {"map_prior": str(route2)}, domain)
        with open(out / "phases.csv") as f:
            rows = list(csv.DictReader(f))
        late = [r for r in rows if r["status"] != "inferred"]
        slow = max(float(r["wall_s"]) for r in rows)
        print(f"pass {j} live: {scored(out, case, j, map_rel)}; {len(rows)} phases, {len(late)} not inferred, "
              f"the slowest {slow:.3f} s (a phase every {phase_m / (LATER[j][1] / 3.6):.3f} s)", flush=True)

if __name__ == "__main__":
    main()
