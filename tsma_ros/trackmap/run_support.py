"""One pass as one problem (issue 35, item 2): the run's support along the whole run, on smooth rail.

Phase by phase, each phase reads its support's low wavenumbers from its own 8 m, tied to the last
sleeper the phase before made final, and every later phase keeps what it read. Those are the
directions an accelerometer tells least (the rail's static deflection follows 1/k, and a constant
added to it moves no acceleration): on study 4.2c's starts the phases drifted by phase-wide
-14 % to +15 % with a sigma of 0.2-2 %, on the inference model's own data as much as on the
converged truth, and with the sleeper grid exact as much as with it read.

Solved along the whole run, every sample sees every sleeper it answers to at once, and the
posterior holds what the whole run tells of the support's long waves: the joint solve
(trackmap/solve.py) of this run alone, set as the run's level is (trackmap/run_level.py: one
segment, undamped), with
- the rail held smooth (the phases' likelihood test found it so; one pass cannot split a level
  from the support, and a level left free took 14 % of the support's signal),
- the railpad as configured, as the phases hold it (free, it took up the inference model's own
  error: +9 % to +24 % off on a pad as configured; `tsma calibrate --free pad_stiffness` frees it),
- the run's load the measured one, or the config's known to the vehicle's tolerance
  (sleepers.vehicle_uncertainty): left at the map's 15 %, it traded with the support's level,
- the sleeper grid's offset and scale the run's own unknowns, started where the ripple along the
  run puts them (grid_from_ripple), and the start state the segment's own modes,
all of them marginalised in each sleeper's sigma (the vehicle's other properties are not: a
property's one Gauss-Newton step from the solution on the model moved by it, as the phases
propagate theirs, overstated its effect six times here: the bogie's mass 3 % off, 5 % in ln k by
the step and 0.8 % re-solved); and on neighbouring sleepers' ln k the phases' regulariser as a
prior: Huber's, its corner (sleepers.huber_delta, 5 %) its scale too. Without it
study 4.2c's starts were 0.95-2.18 % off, two of five over 2 %; with it 1.03-1.85 % (a scale of 3 %
smoothed the soft spots: 2.55-2.90 %; 8 % gave 1.25-1.85 %). A hanging sleeper (13.5 MN/m among
60) is read at 14.0-14.1 either way.

Offline only: 2.5-3.5 s for 75 m (study 4.14), where the train has 2.25 s: the phases stay the train's path.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..config import Config
from ..inference.grid import RIPPLE_SCALES
from ..model import simulation
from . import joint
from .passdata import PassData
from .run_level import RUN_DAMPING, RUN_SEGMENT_M, split_runs

SMOOTH_Q = 1e-6  # the level's amplitude^2 (of the spectrum's) the rail is held at: 0.1 % of its amplitude
PAD_HELD_SD = 1e-4  # ln: the railpad as configured
# A long run is solved in windows of this much track, each with its own grid, load and start state
# and OVERLAP_M of data either side whose sleepers it does not give (the start transient, the
# beam's reach): a run's solve grows faster than its length (75 m 3 s, 140 m 8 s, 300 m 40 s and
# 1 GB), windows as their number
WINDOW_M = 150.0
OVERLAP_M = 20.0
RIPPLE_WINDOW_M = 8.0  # the sleeper grid read from the ripple over windows of a phase's length
RIPPLE_SKIP_M = 3.0  # ... from this far into the run (the start transient rings over the first metres)


@dataclass
class RunSupport:
    """One run's support, each sleeper at its chainage on the config's grid (the name the phases give
    it: the run's odometry moved by the grid's offset and scale), with its sigma."""

    chainage: np.ndarray  # m: the sleepers the run's data see
    stiffness: np.ndarray  # N/m
    stddev: np.ndarray  # N/m
    offset: float  # m: the sleeper grid against the odometry at the run's start (c_grid = c_odometry + offset)
    scale: float  # the odometry's scale error against the grid
    load: float  # the run's load relative to the config's
    misfit: float  # of the noise variance
    notes: list[str]

    def at(self, chainage: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The sleeper nearest each of ``chainage`` (within half a spacing): (stiffness, stddev,
        found) with NaN where none is."""
        c = np.asarray(chainage, float)
        if self.chainage.size < 2:
            nan = np.full(c.size, np.nan)
            return nan, nan, np.zeros(c.size, bool)
        half = 0.5 * float(np.median(np.diff(self.chainage)))
        j = np.clip(np.searchsorted(self.chainage, c), 1, self.chainage.size - 1)
        j = np.where(np.abs(self.chainage[j - 1] - c) < np.abs(self.chainage[j] - c), j - 1, j)
        found = np.abs(self.chainage[j] - c) <= half
        return (np.where(found, self.stiffness[j], np.nan), np.where(found, self.stddev[j], np.nan), found)


def grid_from_ripple(pd: PassData) -> tuple[float, float]:
    """The sleeper grid along the run, read from the sleeper-passing ripple: (offset at the run's
    start, scale), c_grid = c + offset + (scale - 1)(c - c_start).

    Each RIPPLE_WINDOW_M of the run reads the ripple's phase against the inference model's on a
    uniform track (its level scaled until the model's ripple is as strong as the data's there, as
    a phase does: the phase moves with the level, inference/grid.py), which gives the grid's
    offset there modulo a sleeper; the readings unwrapped along the run, the line through them by
    Siegel's repeated median (an odometer's offset and scale error; a feature's window, read off,
    does not tilt it). The solve starts from it and refines it with everything else: started at
    the odometry's own grid instead, a 0.2 m and 2 per mille odometer (0.42 of a sleeper off at the
    start) took a solve to a grid 20 per mille off and 30 % off in the support."""
    from .solve import frame_for

    cfg = joint.pass_config(pd)
    Ls = cfg.track.sleeper_spacing
    nu = joint.Nuisance()
    frame = frame_for([pd], [nu], cfg.track.sleeper_offset, Ls, 1, RUN_SEGMENT_M)
    x_ref = float(pd.runs[0].chainage[0])
    xs, offs = [], []
    for seg in joint.segments(pd, RUN_SEGMENT_M):
        sm = joint._segment_model(pd, seg, frame, nu, cfg, 1.0)
        k0 = np.full(sm.n_b, cfg.ce.D_mean)
        K = k0[None, :] * RIPPLE_SCALES[:, None]
        level = joint._beam_level(sm, frame, np.zeros(frame.n_m))
        acc = simulation.simulate_batch(K, sm.x, cfg, None, level)[0]
        xt, target, ok = sm.xt[1:], sm.target, sm.w > 0
        for a in np.arange(float(xt[0]) + RIPPLE_SKIP_M, float(xt[-1]) - RIPPLE_WINDOW_M, RIPPLE_WINDOW_M):
            m = ok & (xt >= a) & (xt < a + RIPPLE_WINDOW_M)
            if np.count_nonzero(m) < 100:
                continue
            ph = np.exp(-2j * np.pi * xt[m] / Ls)
            zd = np.sum((target[m] - target[m].mean()) * ph)
            zm = np.sum((acc[:, m] - acc[:, m].mean(axis=1, keepdims=True)) * ph[None, :], axis=1)
            if abs(zd) == 0 or np.any(np.abs(zm) == 0):
                continue
            amp, angle = np.log(np.abs(zm)), np.unwrap(np.angle(zm))
            at = float(np.clip(np.log(abs(zd)), amp.min(), amp.max()))
            rising = np.all(np.diff(amp) > 0)  # read the phase where the model's ripple is the data's
            model = float(np.interp(at, amp, angle)) if rising else float(angle[RIPPLE_SCALES.size // 2])
            xs.append(float(np.median(xt[m])))
            offs.append(((np.angle(zd) - model + np.pi) % (2 * np.pi) - np.pi) * Ls / (2 * np.pi))
    if not offs:
        return 0.0, 1.0
    y = np.array(offs)
    for i in range(1, y.size):  # each reading the one nearest the last (the offset is modulo a sleeper)
        y[i] = y[i - 1] + (y[i] - y[i - 1] + Ls / 2) % Ls - Ls / 2
    x = np.array(xs) - x_ref
    if y.size < 3:
        return float(np.median(y)), 1.0
    with np.errstate(divide="ignore", invalid="ignore"):
        pair = (y[None, :] - y[:, None]) / (x[None, :] - x[:, None])
    np.fill_diagonal(pair, np.nan)
    slope = float(np.median(np.nanmedian(pair, axis=1)))
    return float(np.median(y - slope * x)), 1.0 + slope


def solve_run(pd: PassData, progress=None, max_iterations: int | None = None, near: float = 0.0) -> RunSupport:
    """The support of ``pd`` (one run) on smooth rail, solved along the whole run, in-process;
    ``near``: the grid's offset at the run's start that names the sleepers (of the values the
    ripple cannot tell apart, a sleeper apart, the one nearest it; the window before's, carried)."""
    from . import solve as jsolve

    cfg = joint.pass_config(pd)
    prior = pd.load if pd.load is not None else (0.0, max(cfg.sleepers.vehicle_uncertainty, 1e-4))
    off0, scale0 = grid_from_ripple(pd)
    nus = [joint.Nuisance(offset=off0, scale=scale0, load_prior=prior, load=prior[0])]
    sol = jsolve.solve([pd], nus, k_mean=cfg.ce.D_mean, progress=progress,
                       max_iterations=max_iterations or jsolve.MAX_ITERATIONS, damping=RUN_DAMPING,
                       segment_m=RUN_SEGMENT_M, q0=SMOOTH_Q, fit_q=False, pad_sd=PAD_HELD_SD, grid_scan=1,
                       smooth=(cfg.sleepers.huber_delta, cfg.sleepers.huber_delta))
    nu = sol.nuisances[0]
    x = pd.runs[0].chainage
    x_ref = float(x[0])
    # The sleepers on the config's grid, as the phases give them: the data moved onto the grid by
    # the offset and scale (c_frame = c + offset + (scale - 1)(c - x_ref)). The ripple tells the
    # offset modulo a sleeper; of its values the one nearest the odometry at the run's start names
    # each sleeper, as the phases' grid does (inference/grid.py).
    whole = round((nu.offset - near) / sol.frame.spacing) * sol.frame.spacing
    cs = sol.frame.sleeper_chainage() - whole
    # the sleepers the data see: under the run's wheels (the beam's frame reaches beyond, on its prior)
    c_frame = x + nu.offset + (nu.scale - 1.0) * (x - x_ref) - whole
    seen = (cs >= float(np.min(c_frame))) & (cs <= float(np.max(c_frame)))
    k = np.exp(sol.lnk)
    sd = k * np.sqrt(np.maximum(sol.cov_diag[: sol.frame.n_s], 0.0))
    load = math.exp(nu.load) - 1.0
    notes = list(sol.notes) + [
        f"the run's support solved along the run (the joint solve of this run alone, the rail smooth): "
        f"{sol.iterations} iterations, the sleeper grid {1e3 * (nu.offset - whole):+.0f} mm and "
        f"{1e3 * (nu.scale - 1.0):+.2f} per mille from the odometry's, load {100 * load:+.1f} %, "
        f"misfit {sol.nu[0]:.2f} of the noise, {sol.wall_s:.0f} s"]
    return RunSupport(cs[seen], k[seen], sd[seen], float(nu.offset - whole), float(nu.scale), load, float(sol.nu[0]),
                      notes)


def wanted(cfg: Config, solver: str, uneven: bool) -> bool:
    """Is a replay's profile the run's solve? The sleepers solver's, with sleepers.smoother run,
    where the phases found the rail smooth (``uneven`` False: there one pass cannot split the
    rail's level from the support, and the profile stays the phases', whose sigma says so).
    `tsma batch` and `map ingest` keep the phases' profile, as the train publishes it: the map's
    joint solve solves the support over all its passes."""
    return solver == "sleepers" and cfg.sleepers.smoother == "run" and not uneven


def refine(pd: PassData, chainage: np.ndarray, stiffness: np.ndarray, stddev: np.ndarray,
           max_gap_samples: int) -> tuple[np.ndarray, np.ndarray, list[str], int]:
    """A pass's profile rows (by chainage, each sleeper once) with every sleeper that a run's solve
    sees taken from it: (stiffness, stddev, notes, sleepers replaced). A run the IMU cut is solved
    as runs of its own (run_level.split_runs); a sleeper no solve sees keeps the phases' value,
    and a pass whose stamps jumped back (its runs over the same sleepers) or a solve that fails
    keeps the phases' profile, with the reason in the notes."""
    from .banded import NotPositiveDefinite

    k, sd = np.array(stiffness, float), np.array(stddev, float)
    if len(pd.runs) > 1:
        return k, sd, [f"{len(pd.runs)} runs (the stamps jumped back): the phases' profile"], 0
    runs, notes = split_runs(pd, max_gap_samples)
    limit = joint.pass_config(pd).sleepers.trusted_misfit
    replaced = 0
    c = np.asarray(chainage, float)
    for i, run in enumerate(runs):
        if run.runs[0].acc.size < 200:
            notes.append(f"run {i}: {run.runs[0].acc.size} samples, too few for the run's support")
            continue
        near = None  # the grid carried from window to window (an odometer's scale error drifts it)
        for lo, hi, part in windows(run):
            x_ref = float(part.runs[0].chainage[0])
            try:
                rs = solve_run(part, near=0.0 if near is None else near[0] + (near[1] - 1.0) * (x_ref - near[2]))
            except (NotPositiveDefinite, np.linalg.LinAlgError, ValueError) as exc:
                return (np.array(stiffness, float), np.array(stddev, float),
                        notes + [f"run {i}: the run's support not solved ({exc}): the phases' profile"], 0)
            span = ("" if not (np.isfinite(lo) or np.isfinite(hi)) else f", to {hi:.0f} m" if not np.isfinite(lo)
                    else f", from {lo:.0f} m" if not np.isfinite(hi) else f", {lo:.0f}-{hi:.0f} m")
            where = f"run {i}{span}"
            notes.append(f"{where}: " + rs.notes[-1])
            # Kept only where the rail held smooth explains the data, as a phase's fit is trusted
            # (sleepers.trusted_misfit; smooth rail: 0.90-1.03 noise variances over study 4.14's
            # cases). Rails the phases took for smooth, the low spectrum x0.01-0.05 under a 2e-3 m/s^2
            # sensor floor, left 1.42-13.6 and read the support 3.5-11.9 % off with +-1 sigma holding
            # 17-31 % (the phases': 3.7-16.1 %, 50-52 %).
            if rs.misfit > limit:
                return (np.array(stiffness, float), np.array(stddev, float),
                        notes + [f"{where}: the rail held smooth leaves {rs.misfit:.2f} noise variances of misfit "
                                 f"(over {limit:g}): not smooth enough to solve the support along the run; "
                                 "the phases' profile"], 0)
            near = (rs.offset, rs.scale, x_ref)
            k_run, sd_run, found = rs.at(c)
            found &= np.isfinite(k_run) & np.isfinite(sd_run) & (c >= lo) & (c < hi)
            k[found], sd[found] = k_run[found], sd_run[found]
            replaced += int(found.sum())
    return k, sd, notes, replaced


def windows(pd: PassData) -> list[tuple[float, float, PassData]]:
    """A run as the parts its support is solved in: (first chainage, end chainage it gives, its
    data with OVERLAP_M more either side); one part, unbounded, where it is at most WINDOW_M and
    its overlaps long."""
    from .passdata import Run

    r = pd.runs[0]
    x = r.chainage
    x0, x1 = float(x[0]), float(x[-1])
    n = max(1, round((x1 - x0 - 2 * OVERLAP_M) / WINDOW_M))
    if n == 1:
        return [(-np.inf, np.inf, pd)]
    edges = x0 + OVERLAP_M + (x1 - x0 - 2 * OVERLAP_M) * np.arange(n + 1) / n
    edges[0], edges[-1] = -np.inf, np.inf
    out = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        a = int(np.searchsorted(x, max(lo - OVERLAP_M, x0)))
        b = int(np.searchsorted(x, min(hi + OVERLAP_M, x1), side="right"))
        part = Run(r.t0_ns + int(round(a * r.dt * 1e9)), r.dt, x[a:b], r.acc[a:b], r.valid[a:b])
        out.append((float(lo), float(hi), PassData(pd.config, pd.noise_sd, [part], pd.geometry, pd.load)))
    return out
