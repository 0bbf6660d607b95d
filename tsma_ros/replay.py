"""`tsma replay`: offline inference of a recorded bag through the shared pipeline."""

from __future__ import annotations

import sys
from pathlib import Path

from .config import Config
from .io import bag_reader, measurements
from .io.outputs import OutputDir, plot_profile
from .pipeline import Pipeline, Summary


class OutputExists(ValueError):
    pass


def load(bag: str | Path, cfg: Config, imu_topic: str, odom_topic: str):
    data = bag_reader.read_bag(bag)
    for w in data.warnings:
        print(f"tsma replay: warning: {w}", file=sys.stderr)
    samples = measurements.samples_from_bag(data, imu_topic, odom_topic)
    meas = measurements.to_grid(samples, cfg.integrator.dt)
    meas.truth = measurements.truth_from_bag(data)
    return data, meas


def replay(bag: str | Path, out: str | Path, cfg: Config, seed: int = 0, imu_topic: str = "/bogie/imu",
           odom_topic: str = "/odom", solver: str = "ce", progress: bool = True) -> Summary:
    out = Path(out)
    if out.exists() and any(out.iterdir()):
        raise bag_reader.BagError(f"output folder '{out}' is not empty (use --force to start again)")
    data, meas = load(bag, cfg, imu_topic, odom_topic)
    od = OutputDir(out)
    pipe = Pipeline(cfg, od, seed=seed, solver=solver)
    pipe.summary.rejected = {k: v for k, v in meas.rejected.items() if v}
    pipe.summary.warnings = list(data.warnings)
    bar = None
    n_total = _count_phases(pipe, meas)
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_total, unit="phase", desc="replay", leave=False)
    try:
        while (sp := pipe.ready(meas)) is not None:
            r = pipe.run(sp, meas)
            if r.status != "inferred":
                print(f"tsma replay: warning: phase {r.index} {r.status}: {r.reason}", file=sys.stderr)
            if bar is not None:
                bar.set_postfix_str(f"phase {r.index} {r.status} {r.wall_s:.1f}s")
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
        od.close()
        pipe.score(meas.truth)
        fits = [(meas.chainage[r.fit_t - meas.j_base], r.fit_acc) for r in pipe.results if r.fit_t is not None]
        plot_profile(out / "profile.png", od.profile, meas.truth, meas.chainage, meas.acc, fits,
                     f"{Path(bag).name}: TSMA ({solver}), population {cfg.ce.population}")
    return pipe.summary


def _count_phases(pipe: Pipeline, meas) -> int:
    from .inference.phases import first_sleeper, spec

    s_first = first_sleeper(float(meas.chainage[0]), pipe.cfg)
    n = 0
    while spec(n, s_first, meas.chainage, pipe.cfg) is not None:
        n += 1
    return n
