"""`tsma calibrate`: the vehicle's own parameters from its own passes.

Each Gauss-Newton iteration replays every pass with the ``sleepers`` solver on the current vehicle
(passes in parallel, one task each) and sums the phases' vehicle evidence (inference/calibration.py:
the normal equations in the vehicle's log-parameters with each pass's stiffness re-fitted). The
step moves the free parameters; the rest stay at their configured values. It stops when no free
parameter moves by more than a tenth of its standard deviation.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import multiprocessing
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .config import VEHICLE_PROPERTIES, Config, ConfigError, make_config
from .inference import calibration
from .inference.calibration import VehicleEvidence

# What changes in service: the carriage's load (passengers) and the suspension as it ages. The
# frame's and the wheelset's masses are steel, and the Hertz contact stiffness is the wheel and rail
# profiles'; freeing them lets the model's own error (in the sleeper-passing ripple) leak into them.
DEFAULT_FREE = ("mc", "cp", "cs", "kp", "ks")
DEFAULT_PRIOR_STD = 0.10  # relative: data-sheet values of an in-service vehicle, loads and ageing included
MAX_ITERATIONS = 6
CONVERGED = 0.1  # stop when every free parameter moves by less than this many of its stds
# A pass whose phases hold less information on a parameter than this fraction of the prior's
# says nothing about it on its own (recorded per pass).
PASS_INFORMATION = 0.25


@dataclass
class PassEvidence:
    bag: str
    evidence: VehicleEvidence
    phases: int = 0
    inferred: int = 0
    reason: str = ""
    chainage: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))


@dataclass
class Calibration:
    cfg: Config  # the start config with the calibrated vehicle
    start: dict[str, float]
    value: dict[str, float]
    std: dict[str, float]  # absolute, same units as the value; nan for the parameters kept fixed
    status: dict[str, str]  # identified / weakly identified / not identified / fixed, with reasons
    passes: list[PassEvidence]
    iterations: int
    calibration_id: str
    weakest: tuple[float, dict[str, float]] | None = None
    history: list[tuple[np.ndarray, float, float]] = field(default_factory=list)

    def line(self) -> str:
        parts = []
        for name in self.value:
            if name not in self.std or not math.isfinite(self.std[name]):
                continue
            ch = self.value[name] / self.start[name] - 1.0
            parts.append(f"{name} {100 * ch:+.1f}% (+-{100 * self.std[name] / self.value[name]:.1f}%)")
        used = sum(1 for p in self.passes if p.inferred)
        return (f"calibrated {self.calibration_id} from {used} passes in {self.iterations} iterations: "
                + ", ".join(parts))


def vehicle_id(bag: str | Path) -> str:
    """The vehicle id a bag records (its MCAP metadata ``tsma``, key ``vehicle_id``), or ''."""
    from .io import bag_reader

    return bag_reader.read_metadata(bag).get("vehicle_id", "")


def pass_evidence(bag: str, overrides: dict, seed: int = 0) -> PassEvidence:
    """Replay one bag with the sleepers solver and the given config; the summed vehicle evidence.

    A task of its own (a worker process): takes and returns plain data only."""
    from .io.bag_reader import BagError
    from .pipeline import Pipeline
    from .replay import load

    cfg = make_config(overrides)
    try:
        _, runs = load(bag, cfg, "/bogie/imu", "/odom")
    except BagError as exc:
        return PassEvidence(bag, VehicleEvidence.zero(), reason=str(exc))
    pipe = Pipeline(cfg, None, seed=seed, solver="sleepers", keep_results=False, collect_vehicle=True)
    ev = VehicleEvidence.zero()
    c, k = [], []
    for i, meas in enumerate(runs):
        if i:
            pipe.new_run("stamps jumped back")
        while (sp := pipe.ready(meas)) is not None:
            r = pipe.run(sp, meas)
            if r.vehicle_evidence is not None:
                ev = ev + r.vehicle_evidence
                c.append(r.chainage)
                k.append(r.stiffness)
    s = pipe.summary
    reason = "" if s.inferred else "no phase could be inferred"
    return PassEvidence(bag, ev, s.phases, s.inferred, reason,
                        np.concatenate(c) if c else np.zeros(0), np.concatenate(k) if k else np.zeros(0))


def _overrides(cfg: Config) -> dict:
    return {f.name: dataclasses.asdict(getattr(cfg, f.name)) for f in dataclasses.fields(cfg)}


def _with_theta(cfg: Config, start: Config, theta: np.ndarray) -> Config:
    return cfg.replace(vehicle={n: float(getattr(start.vehicle, n) * math.exp(theta[i]))
                                for i, n in enumerate(VEHICLE_PROPERTIES)})


def calibrate(bags: list[str], cfg: Config, free: tuple[str, ...] = DEFAULT_FREE,
              prior_std: float = DEFAULT_PRIOR_STD, workers: int = 2, progress: bool = True,
              seed: int = 0, max_iterations: int = MAX_ITERATIONS) -> Calibration:
    """Gauss-Newton on the free vehicle parameters over all phases of all passes."""
    for n in free:
        if n not in VEHICLE_PROPERTIES:
            raise ConfigError(f"--free: '{n}' is not a vehicle property (known: {', '.join(VEHICLE_PROPERTIES)})")
    free_idx = [VEHICLE_PROPERTIES.index(n) for n in free]
    # the calibration's own replays: no uncertainty terms (the evidence is collected regardless)
    start = cfg
    theta = np.zeros(len(VEHICLE_PROPERTIES))
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=max_iterations * len(bags), unit="pass", desc="calibrate", leave=False)
    # spawn: the kernel's threading layer must not be forked mid-use
    pool = (ProcessPoolExecutor(max_workers=max(1, min(workers, len(bags))),
                                mp_context=multiprocessing.get_context("spawn")) if workers > 1 else None)
    passes: list[PassEvidence] = []
    st = None
    status: dict[str, str] = {}
    active = list(free_idx)
    iterations = 0
    history: list[tuple[np.ndarray, float, float]] = []  # (theta, chi2, n) of each iteration
    try:
        for it in range(max_iterations):
            iterations = it + 1
            ov = _overrides(_with_theta(cfg, start, theta))
            if pool is not None:
                futs = [pool.submit(pass_evidence, b, ov, seed) for b in bags]
                passes = []
                for f in futs:
                    passes.append(f.result())
                    if bar is not None:
                        bar.update(1)
            else:
                passes = []
                for b in bags:
                    passes.append(pass_evidence(b, ov, seed))
                    if bar is not None:
                        bar.update(1)
            for p in passes:
                if p.reason and bar is None:
                    print(f"tsma calibrate: warning: {p.bag}: {p.reason}", file=sys.stderr)
            total = VehicleEvidence.zero()
            for p in passes:
                if p.inferred:
                    total = total + p.evidence
            if total.n == 0:
                raise ConfigError("no pass gave a phase to calibrate on")
            if it == 0:
                # a parameter the passes together say (almost) nothing about stays as it was
                active = []
                for i in free_idx:
                    info = total.A[i, i] / total.overlap
                    if info * prior_std**2 < PASS_INFORMATION:
                        status[VEHICLE_PROPERTIES[i]] = (f"kept: the passes hold too little information on it "
                                                         f"(alone they would know it to "
                                                         f"+-{100 / math.sqrt(max(info, 1e-300)):.0f}%)")
                    else:
                        active.append(i)
                if not active:
                    break
            st = calibration.step(total, theta, active, prior_std, cfg.sleepers.model_error)
            history.append((theta.copy(), total.chi2, total.n))
            theta = theta + st.delta
            if bar is not None:
                worst = max(abs(st.delta[i]) / st.std[i] for i in active)
                bar.set_postfix_str(f"iteration {it + 1}: largest step {worst:.2f} sigma")
            if all(abs(st.delta[i]) < CONVERGED * st.std[i] for i in active):
                break
    finally:
        if bar is not None:
            bar.close()
        if pool is not None:
            pool.shutdown()
    final = _with_theta(cfg, start, theta)
    names = list(VEHICLE_PROPERTIES)
    value = {n: float(getattr(final.vehicle, n)) for n in names}
    std: dict[str, float] = {}
    weakest = None
    if st is not None:
        for i in active:
            std[names[i]] = float(value[names[i]] * st.std[i])
            status.setdefault(names[i], calibration.identification(st.std[i], prior_std))
        if len(active) > 1:
            weakest = calibration.weakest_direction(total, active)
    for n in names:
        status.setdefault(n, "fixed (not in --free)")
    digest = hashlib.sha256(repr(sorted(value.items())).encode()).hexdigest()[:10]
    cid = f"calibration-{digest}"
    final = final.replace(vehicle={"calibration": cid})
    return Calibration(final, {n: float(getattr(start.vehicle, n)) for n in names}, value, std, status, passes,
                       iterations, cid, weakest, history)


def write_yaml(cal: Calibration, path: str | Path) -> None:
    """The calibrated ``vehicle`` section, as `tsma replay --config`, `tsma batch --config` and the
    node's ``vehicle_file`` take it; each value's std, the passes it rests on and how far the data
    identify it are comments beside it."""
    v = cal.cfg.vehicle
    used = [p for p in cal.passes if p.inferred]
    lines = [f"# tsma calibrate: {cal.calibration_id}, from {len(used)} passes "
             f"({sum(p.inferred for p in used)} phases), {cal.iterations} Gauss-Newton iterations",
             "# passes: " + ", ".join(Path(p.bag).name for p in used),
             "vehicle:"]
    for f in dataclasses.fields(v):
        val = getattr(v, f.name)
        if isinstance(val, str):
            text = f'"{val}"'
        elif isinstance(val, float):
            text = f"{val:.6g}" if f.name in VEHICLE_PROPERTIES else repr(val)
        else:
            text = str(val)
        note = ""
        if f.name in VEHICLE_PROPERTIES:
            s = cal.std.get(f.name, float("nan"))
            ch = val / cal.start[f.name] - 1.0
            sd = f"std {s:.3g} ({100 * s / val:.1f}%)" if math.isfinite(s) else "std -"
            note = f"  # {sd}, {100 * ch:+.1f}% from {cal.start[f.name]:.6g}, {len(used)} passes; {cal.status[f.name]}"
        lines.append(f"  {f.name}: {text}{note}")
    if cal.weakest is not None:
        sd, w = cal.weakest
        lines.append(f"# least known combination (data alone +-{100 * sd:.1f}%): "
                     + " ".join(f"{c:+.2f} ln {n}" for n, c in w.items()))
    Path(path).write_text("\n".join(lines) + "\n")
