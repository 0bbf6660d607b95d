"""`tsma`: the offline command line (simulate, replay, batch, map, calibrate, play, evaluate).

User mistakes end with one line on stderr and exit status 2; internal errors with status 1.
"""

from __future__ import annotations

import argparse
import math
import shutil
import sys
from pathlib import Path

import numpy as np

from .config import SOLVERS, ConfigError, TrackMap, load_config, validate
from .io.bag_reader import BagError
from .model.irregularity import IrregularityError
from .profiles import ProfileError
from .trackmap.prior import PriorError
from .trackmap.store import StoreError

EXIT_OK, EXIT_INTERNAL, EXIT_USAGE = 0, 1, 2


class UsageError(ValueError):
    """A command-line mistake: reported in one line, exit status 2."""


USER_ERRORS = (UsageError, ProfileError, BagError, ConfigError, StoreError, IrregularityError, PriorError)


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, not the usage block
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(EXIT_USAGE)


def _prepare_out(path: Path, force: bool) -> None:
    if path.exists():
        if not force:
            raise UsageError(f"output '{path}' exists (use --force to replace it)")
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink()


def cmd_simulate(args: argparse.Namespace) -> int:
    from . import profiles, synthetic

    if args.noise is not None and args.noise_abs is not None:
        raise UsageError("give --noise (a fraction of the signal) or --noise-abs (m/s^2 RMS), not both")
    if args.noise_abs is not None and not (math.isfinite(args.noise_abs) and args.noise_abs > 0):
        raise UsageError(f"--noise-abs must be a positive m/s^2 RMS, got {args.noise_abs:g}")
    noise = 0.0 if args.noise_abs is not None else (0.03 if args.noise is None else args.noise)

    cfg = load_config(args.config)
    vehicle = {}
    if args.vehicle is not None:
        vehicle["model"] = args.vehicle
    if args.sensor_x is not None:
        vehicle["sensor_x"] = args.sensor_x
    if vehicle:
        cfg = cfg.replace(vehicle=vehicle)
        validate(cfg)
    prof = profiles.resolve(args.profile, cfg.track, seed=args.seed, length_m=args.length_m)
    cfg = cfg.replace(track={"sleeper_spacing": prof.sleeper_spacing, "sleeper_offset": prof.sleeper_offset})
    out = Path(args.out)
    _prepare_out(out, args.force)
    from .model import irregularity

    # the rail's level over the whole profile and a wheelbase before it (the trailing wheelset)
    wb = cfg.vehicle.wheelbase if cfg.vehicle.model == "bogie" else 0.0
    irr = irregularity.resolve(args.irregularity, float(prof.chainage[0]) - wb - 1.0, float(prof.chainage[-1]) + 1.0,
                               seed=args.irregularity_seed)
    drive = synthetic.simulate_drive(prof, cfg, args.speed_kmh, noise, args.seed, args.start_m, args.end_m,
                                     progress=not args.quiet, fidelity=args.fidelity,
                                     irregularity=irr if irr.chainage.size else None, noise_abs=args.noise_abs)
    synthetic.write_bag(drive, prof, out, cfg.integrator.dt, vehicle_id=args.vehicle_id)
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        synthetic.plot_drive(drive, prof, args.plot)
    rough = ""
    if irr.chainage.size:
        d1 = irregularity.band_passed(irr)
        rough = f", rail irregularity {args.irregularity} (D1 std {1e3 * float(np.std(d1)):.2f} mm)"
    noise_text = f"{noise:g}" if args.noise_abs is None else f"{args.noise_abs:g} m/s^2 RMS"
    print(f"simulated {prof.name}: {drive.chainage[0]:.2f}-{drive.chainage[-1]:.2f} m at {args.speed_kmh:g} km/h, "
          f"{drive.time_s.size} IMU samples, noise {noise_text}, {args.fidelity} fidelity{rough} -> {out}")
    return EXIT_OK


def cmd_replay(args: argparse.Namespace) -> int:
    from .replay import replay

    cfg = load_config(args.config)
    if args.population is not None:
        cfg = cfg.replace(ce={"population": args.population})
        validate(cfg)
    if args.map_prior and args.solver not in (None, "sleepers"):
        raise UsageError(f"--map-prior checks the pass sleeper by sleeper: it needs --solver sleepers, "
                         f"not {args.solver}")
    args.solver = args.solver or ("sleepers" if args.map_prior else "ce")
    out = Path(args.out)
    if out.exists() and args.force:
        shutil.rmtree(out)
    if args.force and args.resume:
        raise UsageError("--force starts again and --resume continues: give one of them")
    summary = replay(args.bag, out, cfg, seed=args.seed, imu_topic=args.imu_topic, odom_topic=args.odom_topic,
                     solver=args.solver, progress=not args.quiet, resume=args.resume, imu_frame=args.imu_frame,
                     map_db=args.map, track_id=args.track_id, vehicle_id=args.vehicle_id, map_prior=args.map_prior)
    print(summary.line())
    return EXIT_OK


def cmd_map_ingest(args: argparse.Namespace) -> int:
    from .trackmap import spool

    try:
        res, total = spool.ingest(args.paths, args.map, args.track_id, args.vehicle_id)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    for note in res.notes:
        print(f"tsma map ingest: warning: {note}", file=sys.stderr)
    for name, why in res.skipped:  # left out with its reason; the rest of its pass went in
        print(f"tsma map ingest: {name}: skipped: {why}", file=sys.stderr)
    for name, why in res.failed:  # a pass that cannot be read is bad input; the others are in
        print(f"tsma map ingest: {name}: failed: {why}", file=sys.stderr)
    print(res.line(total, "map ingest", "spooled passes"))
    return EXIT_USAGE if res.failed else EXIT_OK


def _check_times(args: argparse.Namespace) -> None:
    import datetime as dt

    for name in ("since", "until"):
        value = getattr(args, name, None)
        if value is not None:
            try:
                dt.datetime.fromisoformat(value)
            except ValueError:
                raise UsageError(f"--{name} must be a UTC time in ISO 8601 (2026-12-18T10:00:00+00:00), "
                                 f"got '{value}'") from None


def _on_map(action):
    """A `tsma map` verb on one track map: its times checked, the map opened (it must exist and
    hold the track), closed after."""

    def run(args: argparse.Namespace) -> int:
        from .trackmap.store import MapStore

        _check_times(args)
        store = MapStore(args.db, create=False)
        try:
            store.require_track(args.track_id)
            return action(args, store)
        finally:
            store.close()

    return run


def _spacing() -> float:
    from .config import Track

    return Track().sleeper_spacing


@_on_map
def cmd_map_solve(args: argparse.Namespace, store) -> int:
    from .trackmap import solve

    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    if args.rebuild and (args.since or args.until):
        raise UsageError("--rebuild solves every pass from scratch: it takes no --since or --until")
    mp = load_config(args.config).map if args.config else TrackMap()
    res = solve.solve_map(store, args.track_id, args.since, args.until, args.out, args.workers, args.scheduler,
                          progress=None if args.quiet else (lambda m: print(f"tsma map solve: {m}", file=sys.stderr)),
                          rebuild=args.rebuild, drift=(mp.stiffness_drift, mp.level_drift))
    for w in res.warnings:
        print(f"tsma map solve: warning: {w}", file=sys.stderr)
    print(res.line())
    for pid, why in res.left_out:
        print(f"tsma map solve: warning: pass {pid} left out: {why}", file=sys.stderr)
    if res.solution_id is not None:
        print(f"tsma map solve: solution {res.solution_id} stored in {args.db}"
              + (f", written to {args.out}" if args.out else ""))
    return EXIT_OK


@_on_map
def cmd_map_passes(args: argparse.Namespace, store) -> int:
    from .trackmap import service
    from .trackmap.store import PASS_COLUMNS

    rows = [[getattr(p, c) for c in PASS_COLUMNS] for p in store.passes(args.track_id)]
    service.write_csv(args.out, PASS_COLUMNS, rows)
    print(f"tsma map passes: {args.track_id} -> {args.out}")
    return EXIT_OK


@_on_map
def cmd_map_export(args: argparse.Namespace, store) -> int:
    from .trackmap import service

    if args.prior:
        from .trackmap import prior

        if args.since is not None or args.until is not None:
            raise UsageError("--since/--until window the passes of a profile; a prior is the track's latest solution")
        try:
            mp = prior.export(store, args.track_id, _spacing(), args.start_m, args.end_m)
        except prior.PriorError as exc:
            raise UsageError(str(exc)) from None
        mp.save(args.out)
        print(f"tsma map export: the prior of {args.track_id} (solution {mp.solution_id}, {mp.passes} passes to "
              f"{mp.solution_utc}): {mp.ln_k.size} sleepers {mp.span[0]:.1f}..{mp.span[1]:.1f} m, "
              f"{mp.level_m.size} level nodes")
        return EXIT_OK
    if args.start_m is not None or args.end_m is not None:
        raise UsageError("--start-m/--end-m window a prior: give them with --prior")
    sol = service.latest_solution(store, args.track_id, args.until)
    if sol is not None:  # the joint solution of the latest window (tsma map solve)
        f = service.solution_profile(store, sol)
    else:
        f = service.fused(store, args.track_id, _spacing(), since=args.since, until=args.until)
    ok = f.passes > 0
    service.write_csv(args.out, ["chainage_m", "stiffness_n_per_m", "stddev_n_per_m", "passes"],
                      [[f"{c:.3f}", f"{k:.9g}", f"{s:.6g}", int(n)] for c, k, s, n in
                       zip(f.chainage[ok], f.stiffness[ok], f.stddev[ok], f.passes[ok], strict=True)])
    print(f"tsma map export: {args.track_id} -> {args.out}")
    return EXIT_OK


@_on_map
def cmd_map_alerts(args: argparse.Namespace, store) -> int:
    from .trackmap import service

    alerts = service.refresh_alerts(store, args.track_id, _spacing())
    cols = ["chainage_m", "start_m", "end_m", "kind", "change_fraction", "z", "first_seen_utc", "last_seen_utc"]
    mm = ("chainage_m", "start_m", "end_m")  # to the millimetre (CONVENTIONS.md)
    service.write_csv(args.out, cols, [[f"{a[c]:.3f}" if c in mm else a[c] for c in cols] for a in alerts])
    print(f"tsma map alerts: {args.track_id} -> {args.out}")
    return EXIT_OK


@_on_map
def cmd_map_report(args: argparse.Namespace, store) -> int:
    from .trackmap import report

    report.write(store, args.track_id, _spacing(), args.html)
    print(f"tsma map report: {args.track_id} -> {args.html}")
    return EXIT_OK


def cmd_batch(args: argparse.Namespace) -> int:
    from .trackmap import batch

    if args.workers < 1:
        raise UsageError("--workers must be >= 1")
    try:
        res, total = batch.run(args.bags, args.map, args.track_id, args.vehicle_id, args.solver, args.workers,
                               args.scheduler, args.out, args.config, args.seed, progress=not args.quiet)
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    print(res.line(total))
    return EXIT_INTERNAL if res.failed else EXIT_OK


def cmd_calibrate(args: argparse.Namespace) -> int:
    from . import calibrate
    from .trackmap.batch import bags_in

    cfg = load_config(args.config)
    try:
        bags = [str(b) for b in bags_in(args.bags)]
    except FileNotFoundError as exc:
        raise UsageError(str(exc)) from None
    if not bags:
        raise UsageError("no bag found in " + " ".join(args.bags))
    if not 0 < args.prior_std < 1:
        raise UsageError(f"--prior-std must be in (0, 1), got {args.prior_std:g}")
    ids = {b: calibrate.vehicle_id(b) for b in bags}
    named = sorted({v for v in ids.values() if v})
    if len(named) > 1 and not args.mixed:
        raise UsageError("the bags come from different vehicles (" + ", ".join(named) + "); calibrate one "
                         "vehicle at a time, or give --mixed if one set of parameters is meant for all")
    free = tuple(n.strip() for n in args.free.split(",") if n.strip()) if args.free else calibrate.DEFAULT_FREE
    out = Path(args.out)
    if out.exists() and not args.force:
        raise UsageError(f"output '{out}' exists (use --force to replace it)")
    cal = calibrate.calibrate(bags, cfg, free=free, prior_std=args.prior_std, workers=args.workers,
                              progress=not args.quiet, seed=args.seed)
    out.parent.mkdir(parents=True, exist_ok=True)
    calibrate.write_yaml(cal, out)
    for n, why in cal.status.items():
        if why.startswith("kept"):
            print(f"tsma calibrate: {n} {why}", file=sys.stderr)
    print(cal.line() + f" -> {out}")
    return EXIT_OK


def cmd_evaluate(args: argparse.Namespace) -> int:
    from .evaluation import evaluate, evaluate_joint, evaluate_level_passes, evaluate_run_support, evaluate_uneven

    if args.study == "4.10":
        evaluate_uneven(out=Path(args.out))
    elif args.study == "4.11":
        evaluate_joint(out=Path(args.out), quick=args.quick)
    elif args.study == "4.13":
        evaluate_level_passes(out=Path(args.out))
    elif args.study == "4.14":
        evaluate_run_support(out=Path(args.out))
    elif args.study is not None:
        raise UsageError(f"--study takes 4.10 (one pass, uneven rail), 4.11 (the joint solve), 4.13 (the level) or "
                         f"4.14 (the run's support), "
                         f"got '{args.study}'")
    else:
        evaluate(quick=args.quick, out=Path(args.out))
    return EXIT_OK


def cmd_play(args: argparse.Namespace) -> int:
    from .play import play

    return play(args.bag, rate=args.rate, clock=args.clock, loop=args.loop)


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tsma", description="Track Stiffness Measurement Algorithm (TSMA), offline tools")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    s = sub.add_parser("simulate", help="a synthetic drive as a rosbag2 bag")
    s.add_argument("--profile", default="idealised-140m", help="idealised-140m, field-like[-SEED] or a CSV file")
    s.add_argument("--speed-kmh", type=float, default=120.0)
    s.add_argument("--noise", type=float, default=None, help="noise std as a fraction of the signal RMS (default 0.03)")
    s.add_argument("--noise-abs", type=float, default=None,
                   help="an accelerometer's noise floor instead, m/s^2 RMS (it does not grow with the signal)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--out", required=True)
    s.add_argument("--start-m", type=float, default=None)
    s.add_argument("--end-m", type=float, default=None)
    s.add_argument("--length-m", type=float, default=350.0, help="length of a generated field-like profile")
    s.add_argument("--plot", default=None, help="write a PNG of profile, acceleration and contact force")
    s.add_argument("--fidelity", default="reference", choices=["reference", "inference"],
                   help="reference: the truth from a converged model (4 elements per bay, 0.1 ms, the "
                        "accelerometer's anti-alias filter; default); inference: exactly the inference model")
    s.add_argument("--vehicle", default=None, choices=["half_bogie", "bogie"],
                   help="half_bogie: the paper's (default); bogie: two wheelsets under a pitching frame")
    s.add_argument("--sensor-x", type=float, default=None,
                   help="bogie: the accelerometer's distance from the frame centre, m, positive toward the leading "
                        "wheelset (default 0)")
    s.add_argument("--vehicle-id", default="", help="record this vehicle id in the bag (its custom data)")
    s.add_argument("--irregularity", default="none",
                   help="the rail top's vertical profile: none (default), good (half of low), low or high (the German "
                        "low/high-disturbance spectra, 0.3-70 m), or a CSV with chainage_m,level_m (m, positive down)")
    s.add_argument("--irregularity-seed", type=int, default=0, help="seed of a generated irregularity")
    s.add_argument("--config", default=None, help="YAML of parameter overrides (the simulated truth)")
    s.add_argument("--force", action="store_true", help="replace an existing output")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_simulate)

    r = sub.add_parser("replay", help="offline inference of a bag")
    r.add_argument("bag")
    r.add_argument("--out", required=True)
    r.add_argument("--population", type=int, default=None)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--imu-topic", default="/bogie/imu")
    r.add_argument("--odom-topic", default="/odom")
    r.add_argument("--imu-frame", default=None, help="accept IMU samples of this frame_id only (default: any)")
    r.add_argument("--solver", default=None, choices=list(SOLVERS),
                   help="ce: the paper's cross-entropy (default); lsq: trust-region least squares on the template, "
                        "CE fallback; sleepers: one stiffness per sleeper (the default with --map-prior)")
    r.add_argument("--config", default=None)
    r.add_argument("--force", action="store_true", help="start again in an existing output folder")
    r.add_argument("--resume", action="store_true",
                   help="continue an output folder an interrupted replay left: its phases are not recorded again")
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--map", default=None, help="ingest the pass into this track map (SQLite, e.g. tsma_map.sqlite)")
    r.add_argument("--track-id", default=None, help="the track the pass belongs to (with --map)")
    r.add_argument("--vehicle-id", default="", help="the vehicle that recorded the pass (with --map)")
    r.add_argument("--map-prior", default=None,
                   help="a track map's prior (tsma map export --prior): check the pass against it, alerts.csv")
    r.set_defaults(func=cmd_replay)

    b = sub.add_parser("batch", help="many bags as tasks on dask.distributed, into the track map")
    b.add_argument("bags", nargs="+", help="bag folders, .mcap files, or folders of them")
    b.add_argument("--map", required=True, help="the track map (SQLite)")
    b.add_argument("--track-id", required=True)
    b.add_argument("--vehicle-id", default="")
    b.add_argument("--solver", default="sleepers", choices=list(SOLVERS))
    b.add_argument("--workers", type=int, default=2, help="worker processes of the LocalCluster")
    b.add_argument("--scheduler", default=None, help="an existing cluster's scheduler, tcp://HOST:PORT")
    b.add_argument("--out", default=None, help="keep each bag's replay outputs here")
    b.add_argument("--config", default=None)
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(func=cmd_batch)

    c = sub.add_parser("calibrate", help="the vehicle's parameters from its own passes, as a config file")
    c.add_argument("bags", nargs="+", help="bag folders, .mcap files, or folders of them (one vehicle)")
    c.add_argument("--out", required=True, help="the YAML to write (a vehicle section, and a track section when the "
                   "pad or the sleeper mass is free; std as comments)")
    c.add_argument("--config", default=None, help="the start values and every other setting")
    c.add_argument("--free", default=None,
                   help="comma-separated properties to estimate (default mc,mb,mw,cp,kp,ks; of the vehicle's "
                        "mc,mb,mw,cp,cs,kp,ks,kH and the two-layer track's pad_stiffness,sleeper_mass); the rest "
                        "stay at their configured values")
    c.add_argument("--prior-std", type=float, default=0.10,
                   help="relative std of the configured vehicle values (a Gaussian prior around them), default "
                        "0.10; the pad's is 0.40, the sleeper mass's 0.10")
    c.add_argument("--mixed", action="store_true", help="accept bags of different vehicle ids")
    c.add_argument("--workers", type=int, default=2, help="passes replayed in parallel")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--force", action="store_true", help="replace an existing output")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_calibrate)

    mp = sub.add_parser("map", help="the track map: its passes, profile, alerts and report, the joint solve; the "
                        "node's spooled passes in")
    verbs = mp.add_subparsers(dest="verb", required=True, parser_class=_Parser, metavar="VERB")

    def verb(name: str, help_: str, func, db: bool = True) -> argparse.ArgumentParser:
        v = verbs.add_parser(name, help=help_, description=help_)
        if db:
            v.add_argument("db", metavar="DB", help="the track map (SQLite)")
        v.add_argument("--track-id", required=True)
        v.set_defaults(func=func)
        return v

    v = verb("passes", "the map's passes of a track, as CSV", cmd_map_passes)
    v.add_argument("--out", required=True, help="the CSV to write")
    v = verb("export", "the track's stiffness profile (its latest joint solution, else the passes fused) as CSV, "
             "or with --prior the train's map prior", cmd_map_export)
    v.add_argument("--out", required=True, help="the CSV (with --prior: the .npz) to write")
    v.add_argument("--prior", action="store_true",
                   help="the latest solution as a train's map prior (.npz) for the node and replay")
    v.add_argument("--start-m", type=float, default=None, help="--prior: from this chainage")
    v.add_argument("--end-m", type=float, default=None, help="--prior: up to this chainage")
    v.add_argument("--since", default=None, help="the passes fused from this UTC time (ISO 8601)")
    v.add_argument("--until", default=None, help="the solution, or the passes fused, up to this UTC time (ISO 8601)")
    v = verb("alerts", "the track's alerts (soft spots, changes), refreshed, as CSV", cmd_map_alerts)
    v.add_argument("--out", required=True, help="the CSV to write")
    v = verb("report", "the track's report page (HTML)", cmd_map_report)
    v.add_argument("--html", required=True, help="the page to write")
    v = verb("solve", "stiffness and the rail's level jointly over the track's passes, stored in the map",
             cmd_map_solve)
    v.add_argument("--since", default=None, help="from scratch over the passes from this UTC time (ISO 8601); "
                   "without --since and --until the track's belief is updated with its new passes")
    v.add_argument("--until", default=None, help="from scratch over the passes up to this UTC time (ISO 8601)")
    v.add_argument("--rebuild", action="store_true", help="solve every pass from scratch, and make that the "
                   "track's belief")
    v.add_argument("--config", default=None, help="YAML whose map section sets the belief's drift between passes "
                   "(map.stiffness_drift, map.level_drift)")
    v.add_argument("--out", default=None, help="also write DIR/profile.csv and DIR/geometry.csv")
    v.add_argument("--workers", type=int, default=2, help="local worker processes (a LocalCluster)")
    v.add_argument("--scheduler", default=None, help="an existing dask scheduler (tcp://HOST:PORT) instead")
    v.add_argument("--quiet", action="store_true", help="no progress lines")
    v = verb("ingest", "the node's spooled passes into a track map (idempotent)", cmd_map_ingest, db=False)
    v.add_argument("paths", nargs="+", metavar="SPOOL", help="the node's pass_spool folders or segment files")
    v.add_argument("--map", required=True, help="the track map (SQLite) the spooled passes go into")
    v.add_argument("--vehicle-id", default=None, help="the vehicle (default: the one the node recorded)")

    e = sub.add_parser("evaluate", help="the paper's Section 4 studies -> docs/evaluation.md")
    e.add_argument("--quick", action="store_true", help="shorter tracks and fewer repeats")
    e.add_argument("--study", default=None, help="run one study alone and replace its section (4.10, 4.11, 4.13, 4.14)")
    e.add_argument("--out", default="docs")
    e.set_defaults(func=cmd_evaluate)

    pl = sub.add_parser("play", help="publish a bag onto its ROS topics")
    pl.add_argument("bag")
    pl.add_argument("--rate", type=float, default=1.0)
    pl.add_argument("--clock", action="store_true")
    pl.add_argument("--loop", action="store_true")
    pl.set_defaults(func=cmd_play)
    return p


def _name(args: argparse.Namespace) -> str:
    verb = getattr(args, "verb", None)
    return f"{args.command} {verb}" if verb else args.command


def main(argv: list[str] | None = None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # a usage error (one line said) or --help: its status, returned
        return exc.code if isinstance(exc.code, int) else EXIT_USAGE
    try:
        return args.func(args)
    except USER_ERRORS as exc:
        print(f"tsma {_name(args)}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"tsma {_name(args)}: interrupted; finished results are kept", file=sys.stderr)
        return 130
    except RuntimeError as exc:
        from .trackmap.solve import SolveError

        if not isinstance(exc, SolveError):
            raise
        print(f"tsma {_name(args)}: error: {exc}", file=sys.stderr)
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
