"""`tsma replay`: offline inference of a recorded bag through the shared pipeline."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from .config import Config
from .io import bag_reader, measurements
from .io.outputs import OutputDir, plot_profile, write_profile
from .pipeline import Pipeline, Summary


class OutputExists(ValueError):
    pass


def load(bag: str | Path, cfg: Config, imu_topic: str, odom_topic: str, imu_frame: str | None = None):
    """The bag's data and its runs on the model grid (one per stretch of increasing stamps)."""
    data = bag_reader.read_bag(bag)
    for w in data.warnings:
        print(f"tsma replay: warning: {w}", file=sys.stderr)
    runs = measurements.runs_from_bag(data, imu_topic, odom_topic, imu_frame or None,
                                      new_run_after_s=cfg.phases.new_run_after_s)
    grids = []
    for i, samples in enumerate(runs):
        try:
            grids.append(measurements.to_grid(samples, cfg.integrator.dt))
        except bag_reader.BagError as exc:
            if len(runs) == 1:
                raise
            print(f"tsma replay: warning: run {i + 1} skipped: {exc}", file=sys.stderr)
    if not grids:
        raise bag_reader.BagError("no run of the bag has usable data")
    try:
        truth = measurements.truth_from_bag(data)
    except Exception as exc:  # the truth is optional: a damaged one costs the scoring, not the replay
        truth = None
        print(f"tsma replay: warning: /tsma/true_stiffness cannot be read, no scoring: {bag_reader.BagError(str(exc))}",
              file=sys.stderr)
    for g in grids:
        g.truth = truth
    return data, grids


def replay(bag: str | Path, out: str | Path, cfg: Config, seed: int = 0, imu_topic: str = "/bogie/imu",
           odom_topic: str = "/odom", solver: str = "ce", progress: bool = True, resume: bool = False,
           imu_frame: str | None = None, map_db: str | Path | None = None, track_id: str | None = None,
           vehicle_id: str = "", map_prior: str | Path | None = None) -> Summary:
    """Infer a bag into ``out``. With ``resume`` an output folder left by an interrupted replay
    of the same bag is continued: phases it holds are not recorded again. With ``map_db`` the
    pass is ingested into the track map under ``track_id`` when the replay ends (one transaction:
    the pass is the bag). With ``map_prior`` (a file of ``tsma map export --prior``) each phase is
    checked against the track map, and its change alerts go to alerts.csv."""
    store = None
    if map_db is not None:
        from .trackmap.store import MapStore, StoreError

        if not track_id:
            raise StoreError("--map needs --track-id")
        store = MapStore(map_db)  # a newer schema or a file that is no store fails here, before the work
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not resume:
        raise bag_reader.BagError(f"output folder '{out}' is not empty (use --force to start again, "
                                  "--resume to continue it)")
    mp = None
    if map_prior is not None:
        from .trackmap import prior as map_prior_file

        mp = map_prior_file.load(map_prior)  # PriorError: one line, exit status 2
    data, runs = load(bag, cfg, imu_topic, odom_topic, imu_frame)
    if mp is not None:
        lo, hi = mp.span
        c0 = min(float(m.chainage[0]) for m in runs)
        c1 = max(float(np.max(m.chainage)) for m in runs)
        if c1 < lo - 3.0 or c0 > hi + 3.0:  # another track, or another frame
            print(f"tsma replay: warning: the map prior of '{mp.track_id}' covers {lo:.1f}..{hi:.1f} m and the "
                  f"pass {c0:.1f}..{c1:.1f} m: no overlap, inferred without it", file=sys.stderr)
            mp = None
    od = OutputDir(out, vehicle=cfg.vehicle, track=cfg.track, alerts=mp is not None)
    for note in od.recovered.notes:
        print(f"tsma replay: warning: {note}", file=sys.stderr)
    pipe = Pipeline(cfg, od, seed=seed, solver=solver, map_prior=mp, map_inflation=cfg.sleepers.map_inflation)
    pipe.summary.rejected = {}
    for meas in runs:
        for k, v in meas.rejected.items():
            if v:
                pipe.summary.rejected[k] = pipe.summary.rejected.get(k, 0) + v
    said = len(data.warnings)
    measured_load = measurements.load_from_bag(data, cfg.vehicle.mc)  # the train's load weighing, if it has one
    for w in data.warnings[said:]:  # a load message not usable: said, not dropped silently
        print(f"tsma replay: warning: {w}", file=sys.stderr)
    pipe.measured_load(measured_load)
    pipe.summary.warnings = list(data.warnings)
    pipe.summary.start_ns = int(runs[0].t0_ns)
    pipe.summary.mean_speed = float(np.mean(np.concatenate([m.speed for m in runs])))
    bar = None
    n_total = sum(_count_phases(pipe, meas) for meas in runs)
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, unit="phase", desc="replay", leave=False)
    try:
        last_run_first = 0  # the plot shows the last run's fits: earlier runs' indices are another grid's
        for i, meas in enumerate(runs):
            last_run_first = len(pipe.results)
            if i:
                back = (runs[i - 1].time_ns(runs[i - 1].n - 1) - meas.t0_ns) / 1e9
                note = f"run {i + 1}: stamps jumped back {back:.1f} s, a new run starts here"
                print(f"tsma replay: warning: {note}", file=sys.stderr)
                pipe.finish(runs[i - 1].time_ns(runs[i - 1].n - 1))
                pipe.new_run(note)
            while (sp := pipe.ready(meas)) is not None:
                r = pipe.run(sp, meas)
                for a in r.alerts:
                    print(f"tsma replay: alert: {100 * a.change:+.0f} % stiffness over {a.length_m:.2f} m at "
                          f"{a.chainage_m:.2f} m against the map (z {a.z:+.1f})", file=sys.stderr)
                if r.status != "inferred":
                    print(f"tsma replay: warning: phase {r.index} {r.status}: {r.reason}", file=sys.stderr)
                if bar is not None:
                    bar.set_postfix_str(f"phase {r.index} {r.status} {r.wall_s:.1f}s")
                    bar.update(1)
        pipe.finish(runs[-1].time_ns(runs[-1].n - 1))
    finally:
        if bar is not None:
            bar.close()
        od.close()
        pipe.score(runs[0].truth)
        drift = pipe.drift.state()
        if drift["recalibrate"]:
            pipe.summary.vehicle = drift["message"]
        last = runs[-1]
        fits = [(last.chainage[r.fit_t - last.j_base], r.fit_acc) for r in pipe.results[last_run_first:]
                if r.fit_t is not None]
        plot_profile(out / "profile.png", od.profile, last.truth, last.chainage, last.acc, fits,
                     f"{Path(bag).name}: TSMA ({solver}), population {cfg.ce.population}", od.geometry)
    from .trackmap import passdata, run_support

    geometry = None
    if (out / "geometry.csv").exists():
        rows = (out / "geometry.csv").read_text().splitlines()[1:]  # the header alone: no level (rail smooth)
        if rows:
            geometry = np.loadtxt(rows, delimiter=",", ndmin=2).reshape(-1, 3)
    pipe.summary.geometry_notes = list(pipe.stepper.level_notes)
    lv = pipe.stepper.level
    run_q = pipe.stepper.run_q()  # the run's amplitude, its phases' geometric mean (PhaseStepper.run_q)
    pipe.summary.level_q = float(run_q if run_q is not None else lv.q if lv.q is not None else lv.prior_q)
    # the pass keeps the phases' level for the map, as the node's spool does (PhaseResult.phase_geometry)
    own = [r.phase_geometry for r in pipe.results if r.phase_geometry is not None and len(r.phase_geometry)]
    stored = geometry
    if own:
        g = np.concatenate(own)
        _, newest = np.unique(g[::-1, 0], return_index=True)  # the last phase's where two gave one
        stored = g[::-1][newest]
    pipe.summary.pass_data = passdata.from_measurements(runs, cfg, stored, measured_load)
    # the phases' profile, as the train publishes it: what the map stores of the pass, as `tsma batch`
    # and `map ingest` do (the map solves the support over all its passes itself)
    phases_profile = od.profile.arrays()
    if mp is None and len(od.profile) and run_support.wanted(cfg, solver, pipe.stepper.level.uneven):
        # on smooth rail the support is solved along the whole run, not phase by phase
        # (trackmap/run_support.py): profile.csv, the score, the plot
        if progress:
            print("tsma replay: solving the support along the whole run (offline, a few seconds per 75 m; "
                  "sleepers.smoother: phase keeps the phases')", file=sys.stderr)
        if _run_support(out, pipe, od, cfg):
            pipe.score(runs[0].truth)
            plot_profile(out / "profile.png", od.profile, last.truth, last.chainage, last.acc, fits,
                         f"{Path(bag).name}: TSMA ({solver}, the run's support), population {cfg.ce.population}",
                         od.geometry)
    if geometry is not None and cfg.geometry.smoother == "run" and pipe.stepper.level.uneven:
        # on uneven rail the level is solved along the whole run, not stitched phase by phase
        # (trackmap/run_level.py): geometry.csv, quality.csv, the pass's stored grades, the plot
        from .io.outputs import GeometryStore
        from .trackmap import run_level

        geo, grades, notes = run_level.write(out, pipe.summary.pass_data, cfg, pipe.summary.level_q)
        pipe.summary.geometry_notes += notes
        if geo is not None:
            # the pass keeps the phases' level to be aligned by: the map matches passes by their
            # short waves (under 3 m), which the phases read from their exact responses and a solve
            # of the run alone reads worse (a pass aligned by it fell outside the map's frame)
            pipe.summary.pass_data.quality = [g.as_dict() for g in grades]
            gs = GeometryStore(None)
            for c, z, sd in geo:
                gs.add_row(float(c), float(z), float(sd))
            plot_profile(out / "profile.png", od.profile, last.truth, last.chainage, last.acc, fits,
                         f"{Path(bag).name}: TSMA ({solver}), population {cfg.ce.population}", gs, grades)
    if store is not None:
        from .trackmap import service
        from .trackmap.store import content_hash

        c, k, sd = phases_profile
        s = pipe.summary
        pid, al = service.ingest(store, track_id, content_hash(bag), str(bag), vehicle_id, s.start_ns, s.mean_speed,
                                 solver, cfg, c, k, sd, data=pipe.summary.pass_data)
        if pid is None:
            print(f"tsma replay: {bag} is already in track '{track_id}' of {map_db}: nothing added", file=sys.stderr)
        elif not al.ok:
            print(f"tsma replay: warning: pass stored but not fused: {al.reason}", file=sys.stderr)
        store.close()
    return pipe.summary


def _run_support(out: Path, pipe: Pipeline, od: OutputDir, cfg: Config) -> bool:
    """profile.csv's sleepers from the support solved along the run (trackmap/run_support.py),
    written whole; the phases' profile, as published live, stays in stiffness.mcap. True if
    profile.csv changed."""
    from .trackmap import run_support

    c, k, sd = od.profile.arrays()
    t0 = time.perf_counter()
    k, sd, notes, replaced = run_support.refine(pipe.summary.pass_data, c, k, sd, cfg.phases.max_gap_samples)
    pipe.summary.run_solve_s = time.perf_counter() - t0
    pipe.summary.profile_notes += notes
    if not replaced:
        return False
    for ci, ki, si in zip(c, k, sd, strict=True):
        od.profile.add_row(float(ci), float(ki), float(si))
    write_profile(out / "profile.csv", c, k, sd, od.track)
    return True


def _count_phases(pipe: Pipeline, meas) -> int:
    from .inference.phases import first_sleeper, spec

    s_first = first_sleeper(float(meas.chainage[0]), pipe.cfg)
    n = 0
    while spec(n, s_first, meas.chainage, pipe.cfg) is not None:
        n += 1
    return n
