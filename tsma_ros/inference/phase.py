"""One phase of track (Section 3.3): where it lies, what it gives, and whether its data can be fitted.

Geometry of phase p, in global sleeper indices (chainage = offset + s * Ls):
- the model is the 45 sleepers s0 .. s0+44 with s0 = first + p * kept;
- the first ``known`` (15) carry stiffness inferred before (or the baseline, in phase 1);
- the template spans the ``fitted`` (30) after them; the central ``kept`` (15) are kept;
- the measurement window is the samples whose wheelset chainage lies over the kept sleepers,
  [c(s0+15), c(s0+30)). The model runs from the state at the sample before the window.

The stepper (inference/phases.py) and the solvers share these; they hold no state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..config import Config
from ..io.measurements import Measurements
from . import calibration

__all__ = ["PhaseError", "PhaseResult", "PhaseSpec", "check", "first_sleeper", "local", "longest_run", "spec"]


@dataclass(frozen=True)
class PhaseSpec:
    index: int
    s0: int  # global index of the model's first sleeper
    j_win0: int  # first grid sample of the window
    j_win1: int  # one past the last kept-window sample: the state is carried from j_win1 - 1
    j_obj1: int  # one past the last sample of the objective (window plus window_extra sleepers)


@dataclass
class PhaseResult:
    index: int
    start_m: float
    end_m: float
    status: str  # inferred, skipped, failed
    reason: str
    objective: float = float("nan")
    generations: int = 0
    simulations: int = 0
    wall_s: float = 0.0
    chainage: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stiffness: np.ndarray = field(default_factory=lambda: np.zeros(0))
    stddev: np.ndarray = field(default_factory=lambda: np.zeros(0))
    params: np.ndarray | None = None
    noise_floor: float = float("nan")
    fit_t: np.ndarray | None = None  # grid indices of the fitted samples
    fit_acc: np.ndarray | None = None
    speed: float = float("nan")
    length_m: float = 0.0
    # sleepers solver: what the phase says about the vehicle (inference/calibration.py)
    vehicle_evidence: calibration.VehicleEvidence | None = None
    grid_shift_m: float = 0.0  # where the phase put the sleepers behind the odometry's grid, m
    score: float = float("nan")  # sleepers: misfit plus regulariser (noise energies)
    lam_relative: float = float("nan")  # sleepers: the smoothing weight it chose
    # the loaded longitudinal level over the kept sleepers: rows (chainage m, level m, stddev m)
    geometry: np.ndarray | None = None
    geometry_ahead: np.ndarray | None = None  # the level nearer the train, as it stands (revised later)
    # the phases' own level (stitched by height) where ``geometry`` is the run's smoother's: what
    # a pass stores for the map, which aligns passes by its short waves (under 3 m; the smoother's
    # data are low-passed at 20 Hz)
    phase_geometry: np.ndarray | None = None
    # the track map's test of the sleepers this phase made final: rows of inference/map_prior.Alert
    alerts: list = field(default_factory=list)


class PhaseError(RuntimeError):
    """A phase cannot be inferred from the data it has; it is skipped with this reason."""


def first_sleeper(meas_start_chainage: float, cfg: Config) -> int:
    """Global index of phase 0's model start: the first sleeper the data fully covers, minus known."""
    Ls, off = cfg.track.sleeper_spacing, cfg.track.sleeper_offset
    return int(math.ceil((meas_start_chainage - off) / Ls - 1e-9)) - cfg.phases.known


def spec(index: int, s_first: int, chainage: np.ndarray, cfg: Config, j_base: int = 0) -> PhaseSpec | None:
    """Phase ``index`` if the data reach the end of its window, else None (grid indices global)."""
    ph, tr = cfg.phases, cfg.track
    s0 = s_first + index * ph.kept
    lo = tr.chainage(s0 + ph.known)
    hi = tr.chainage(s0 + ph.known + ph.kept)
    hi_obj = tr.chainage(s0 + ph.known + ph.kept + ph.window_extra)
    if chainage.size == 0 or np.max(chainage) < hi_obj:
        return None
    reach = np.maximum.accumulate(chainage)
    j0 = int(np.searchsorted(reach, lo - 1e-9, side="left"))
    j1 = int(np.searchsorted(reach, hi - 1e-9, side="left"))
    j2 = int(np.searchsorted(reach, hi_obj - 1e-9, side="left"))
    return PhaseSpec(index, s0, j0 + j_base, j1 + j_base, j2 + j_base)


def local(sp: PhaseSpec, meas: Measurements) -> PhaseSpec:
    """The phase with its sample indices in the buffer ``meas`` holds (the node trims its front)."""
    b = meas.j_base
    return PhaseSpec(sp.index, sp.s0, sp.j_win0 - b, sp.j_win1 - b, sp.j_obj1 - b)


def longest_run(flags: np.ndarray) -> int:
    best = cur = 0
    for f in flags:
        cur = cur + 1 if f else 0
        best = max(best, cur)
    return best


def check(sp: PhaseSpec, meas: Measurements, j_state: int, cfg: Config) -> None:
    """Raise PhaseError, with the reason phases.csv gives, if the phase's data cannot be fitted."""
    ph = cfg.phases
    sp, j_state = local(sp, meas), j_state - meas.j_base
    if sp.j_win1 - sp.j_win0 < 3:
        raise PhaseError("window has fewer than 3 samples")
    valid = meas.valid[j_state : sp.j_obj1]
    if not np.all(valid):
        run = longest_run(~valid)
        if run > ph.max_gap_samples:
            raise PhaseError(f"IMU gap of {run} samples (> {ph.max_gap_samples})")
    v = meas.speed[j_state : sp.j_obj1]
    if np.any(np.diff(meas.chainage[j_state : sp.j_obj1]) < 0) or np.min(v) < 0:
        raise PhaseError("chainage decreases within the phase (reversing)")
    if np.min(v) < ph.min_speed:
        raise PhaseError(f"speed {np.min(v):.2f} m/s below the minimum {ph.min_speed:g} m/s")
    if meas.odom_age is not None:
        gap = 2.0 * float(np.max(meas.odom_age[j_state : sp.j_obj1]))  # the farthest point is mid-gap
        if gap > ph.max_odom_gap_s:
            raise PhaseError(f"odometry gap: {gap:.2f} s without odometry (> {ph.max_odom_gap_s:g} s)")
    dt = cfg.integrator.dt
    # the chainage must move as the odometry's own speed says; a jump (a reset, a correction)
    # would put the wheel metres from where it was
    moved = np.diff(meas.chainage[j_state : sp.j_obj1]) / dt
    v_mid = 0.5 * (v[1:] + v[:-1])
    bad = np.abs(moved - v_mid) > np.maximum(0.5 * np.abs(v_mid), 2.0)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise PhaseError(f"odometry jump: chainage moves at {moved[i]:.1f} m/s where the odometry speed is "
                         f"{v_mid[i]:.1f} m/s")
    change = (np.max(v) - np.min(v)) / max(float(np.mean(v)), 1e-9)
    if change > ph.max_speed_change:
        raise PhaseError(f"speed changes by {100 * change:.0f}% within the phase (> {100 * ph.max_speed_change:g}%,"
                         " the range the constant-speed studies validate)")
