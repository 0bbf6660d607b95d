"""Physical and algorithmic parameters, with the paper's tables as defaults.

Every value here is SI. The vehicle is Table 1, the rail Table 2 (single-rail values doubled for the
planar model), the optimiser Table 4. Values the paper does not give are marked as our choice.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

GRAVITY = 9.81
# ce: the paper's cross-entropy on the template; lsq: least squares on the template;
# sleepers: one stiffness per sleeper, regularised Gauss-Newton
SOLVERS = ("ce", "lsq", "sleepers")


VEHICLE_MODELS = ("half_bogie", "bogie")


@dataclass(frozen=True)
class Vehicle:
    """The vehicle (Table 1's values). ``half_bogie`` (the paper's): quarter carriage, half bogie
    frame, one wheelset. ``bogie``: one bogie under its share of the carriage, built from the same
    values: carriage 2 mc on 2 ks, 2 cs; the frame 2 mb bouncing and pitching (inertia
    ``frame_pitch_inertia``); two wheelsets mw ``wheelbase`` apart, each on its own kp, cp and kH;
    the accelerometer ``sensor_x`` from the frame centre, positive toward the leading wheelset."""

    mc: float = 13_400.0  # quarter of the carriage body, kg
    mb: float = 1_600.0  # half the bogie frame, kg
    mw: float = 2_000.0  # wheelset, kg
    cp: float = 20_000.0  # primary damping, Ns/m
    cs: float = 5_000.0  # secondary damping, Ns/m
    kp: float = 0.61e6  # primary stiffness, N/m
    ks: float = 1.05e6  # secondary stiffness, N/m
    kH: float = 1.4e9  # constant Hertzian contact stiffness, N/m
    model: str = "half_bogie"
    wheelbase: float = 3.0  # m, between the bogie's wheelsets (TGV-family bogies)
    # Frame pitch inertia, kg m^2: our choice, the frame (2 mb = 3,200 kg) as a uniform bar over the
    # 3 m wheelbase, 2 mb wb^2 / 12 = 2,400 (published bogie frames lie around 1,500-3,000).
    frame_pitch_inertia: float = 2_400.0
    sensor_x: float = 0.0  # m from the frame centre, positive toward the leading wheelset
    # Which calibration these values come from (`tsma calibrate` writes its id); '' is Table 1's.
    # Recorded with every phase and pass (phases.csv, stiffness.mcap, the track map).
    calibration: str = ""

    @property
    def total_mass(self) -> float:
        """The mass on one wheelset (its static wheel load over g), for either model."""
        return self.mc + self.mb + self.mw


def vehicle_label(v: Vehicle) -> str:
    """Which vehicle parameters a result used: the calibration's id, ``table1`` for the paper's
    values, else ``configured-`` and a hash of the physical values (set by hand)."""
    if v.calibration:
        return v.calibration
    values = tuple(float(getattr(v, n)) for n in VEHICLE_PROPERTIES)
    if values == tuple(float(getattr(Vehicle(), n)) for n in VEHICLE_PROPERTIES):
        return "table1"
    import hashlib

    return "configured-" + hashlib.sha256(repr(values).encode()).hexdigest()[:10]


# The vehicle's physical properties (the uncertain ones): what calibration and the uncertainty
# terms perturb; the model, the geometry and the sensor position are not among them.
VEHICLE_PROPERTIES = ("mc", "mb", "mw", "cp", "cs", "kp", "ks", "kH")
# The two-layer track's properties of the line (not of a sleeper) that calibration may free over
# passes: the railpad and the sleeper's mass. With the vehicle's, the parameters theta of the
# calibration's normal equations and of the published sigma's sensitivities, in this order.
TRACK_PROPERTIES = ("pad_stiffness", "sleeper_mass")
CALIBRATED = VEHICLE_PROPERTIES + TRACK_PROPERTIES


def section_of(name: str) -> str:
    """The config section of a calibrated property: ``vehicle`` or ``track``."""
    return "track" if name in TRACK_PROPERTIES else "vehicle"


def calibrated_value(cfg: Config, name: str) -> float:
    return float(getattr(getattr(cfg, section_of(name)), name))


def with_calibrated(cfg: Config, values: dict[str, float]) -> Config:
    """The config with calibrated properties set, each in its own section."""
    out: dict[str, dict[str, float]] = {}
    for name, v in values.items():
        out.setdefault(section_of(name), {})[name] = float(v)
    return cfg.replace(**out)


@dataclass(frozen=True)
class Track:
    """UIC60 rail pair on discrete sleeper supports (Table 2)."""

    E: float = 2.059e11  # rail Young's modulus, N/m^2
    I_single: float = 3.217e-5  # one rail's second moment of area, m^4
    mu_single: float = 60.64  # one rail's mass per length, kg/m
    sleeper_spacing: float = 0.545  # Ls, m
    sleeper_offset: float = 0.0  # chainage of sleeper 0, m
    # The paper gives no support damping; 1e5 Ns/m per sleeper (both rails) is our documented
    # choice, of the order of ballasted-track values, so the rail's own modes are damped.
    support_damping: float = 1.0e5
    # Euler-Bernoulli elements per sleeper bay; supports stay on the sleeper nodes. The paper's
    # one element per bay puts a hump at mid-span that the rail does not have (docs/method.md).
    elements_per_bay: int = 2
    # The contact includes the rail's own deflection under a point load inside an element
    # (clamped-span flexibility), which cubic elements leave out: the static deflection under the
    # wheel is then exact at any position. False is the paper's plain Hermite contact.
    load_point_flexibility: bool = True
    # two_layer: each support is a railpad (pad_stiffness, pad_damping) on a sleeper of mass
    # sleeper_mass, which rests on the substructure (ballast and subgrade; support_damping is its
    # damping); single_layer: the paper's one massless spring per sleeper. The stiffness k the
    # solvers infer and report stays the paper's global support stiffness, the pad and the
    # substructure in series; the substructure follows from it and the pad (docs/method.md).
    # Defaults, for concrete monoblock sleepers on studded rubber pads: a medium pad of 300 MN/m
    # per rail seat (both seats together 600 MN/m), 25 kN s/m per seat, a 300 kg sleeper (D. Thompson,
    # Railway Noise and Vibration, Elsevier 2009, ch. 3; Zhai, Wang & Cai, Vehicle System Dynamics
    # 47 (2009) for the pad-sleeper-ballast layering).
    model: str = "two_layer"
    pad_stiffness: float = 600.0e6  # N/m, one sleeper's two rail seats together
    pad_damping: float = 50.0e3  # Ns/m, both rail seats
    sleeper_mass: float = 300.0  # kg, one sleeper
    # The rail top's unevenness, a random input of the German track spectra's shape to every
    # solver (inference/irregularity.py): its response is marginalised out of the fit, so uneven
    # rail widens the sigma instead of being fitted as stiffness, and the level it rides on is
    # estimated (geometry.csv). auto: the low-disturbance spectrum with its amplitude estimated from
    # each phase's data (irregularity_scale is the amplitude kept where the data cannot tell it);
    # low, high: that spectrum at irregularity_scale; none: smooth rail, the paper's assumption.
    irregularity: str = "auto"
    irregularity_scale: float = 1.0  # amplitude relative to the spectrum's (0.5: a good line)

    @property
    def EI(self) -> float:
        return self.E * 2.0 * self.I_single

    @property
    def mu(self) -> float:
        return 2.0 * self.mu_single

    def chainage(self, sleeper: Any) -> Any:
        return self.sleeper_offset + sleeper * self.sleeper_spacing

    @property
    def element_length(self) -> float:
        return self.sleeper_spacing / self.elements_per_bay


TRACK_MODELS = ("two_layer", "single_layer")
IRREGULARITY_MODELS = ("auto", "none", "low", "high")
INTEGRATION_SCHEMES = ("wilson", "newmark")


@dataclass(frozen=True)
class Integrator:
    """Time integration: ``dt`` is the sample period of the measurements (the IMU grid); the model
    takes ``substeps`` steps of ``scheme`` inside each sample."""

    dt: float = 1.0e-3
    substeps: int = 2
    # steps per sample of the model the solvers linearise and screen candidates on (0: substeps);
    # each iterate is re-anchored to the model above (docs/method.md, "The converged model")
    linearisation_substeps: int = 1
    # wilson: Wilson-theta (the paper's); newmark: Newmark average acceleration (trapezoidal)
    scheme: str = "newmark"
    theta: float = 1.420815  # Wilson's theta; unused by newmark

    @property
    def step(self) -> float:
        return self.dt / self.substeps


@dataclass(frozen=True)
class CrossEntropy:
    """Cross-entropy settings (Table 4 and Section 3.2), plus the choices the paper leaves open."""

    population: int = 100
    elite: int = 10
    A_mean: float = 0.0  # sleepers, from the first fitted sleeper
    A_std: float = 25.0
    B_mean: float = 2.5  # sleepers
    B_std: float = 5.0
    C_mean: float = 0.0  # N/m x sleepers (area of the Gaussian bump)
    C_std: float = 1.0e8
    D_mean: float = 60.0e6  # phase-1 baseline, N/m (our choice; the paper gives none)
    D_std: float = 20.0e6
    # Later phases re-fit the baseline, starting from the previous phase's, under a Gaussian prior
    # around phase 1's with this relative std: it may follow the track locally but cannot drift
    # away; 0 keeps phase 1's baseline fixed.
    baseline_drift: float = 0.0
    # A fitted change is kept only if it lowers the objective by more than this many noise
    # variances against no change at all: CE always finds some Gaussian, even in pure noise.
    feature_significance: float = 10.0
    B_min: float = 0.3  # sleepers; keeps widths physical (B > 0)
    k_floor: float = 1.0e6  # N/m; keeps every stiffness positive
    smoothing: float = 0.8  # weight of the new elite statistics in the update
    tol: float = 1.0e-3  # convergence: mean change relative to the initial std
    max_generations: int = 60
    agree_tol: float = 0.05  # two runs agree: means within this many initial stds ...
    agree_objective: float = 0.02  # ... or objectives within this relative difference
    max_runs: int = 5
    retry_factor: float = 3.0  # objective above this many noise floors triggers a retry
    max_retries: int = 1
    # Score the population on the forward model linearised in each support's (k/k_ref)^(-3/4),
    # re-centred on the simulated winner until the simulation stops improving
    # (inference/surrogate.py): the same CE, 20-40 times fewer simulations. False scores every
    # candidate by simulation, as the paper does.
    surrogate: bool = True
    surrogate_iterations: int = 6  # linearisations per phase at most
    # Later phases are fitted twice: on phase 1's baseline, and on a baseline that continues the
    # previous phase's change into this phase's sleepers; the lower Eq. 7 wins (docs/method.md).
    # False fits on phase 1's baseline alone.
    carry_change: bool = True
    # The surrogate's grid of first centres also holds a dip of this depth on each single fitted
    # sleeper (a hanging sleeper at 25 % of its neighbours'); 0 leaves them out.
    hanging_start: float = 0.75
    # lsq first refines the previous change carried forward with this many trust-region steps on
    # the simulation; if that fits to within retry_factor noise floors the phase is done
    lsq_quick_steps: int = 6


@dataclass(frozen=True)
class Sleepers:
    """Sleeper-by-sleeper inversion (solver ``sleepers``); all values are our choices."""

    penalty: str = "huber"  # huber, tv or quadratic, on neighbouring ln k differences
    # Huber's corner: differences of ln k beyond 0.05 (5 % between neighbours, above the
    # background's sleeper-to-sleeper change) are penalised linearly, so edges survive.
    huber_delta: float = 0.05
    discrepancy: float = 1.0  # target misfit, in expected noise energies n sigma^2
    # ... less the dimensions the fit takes up: (n - p) sigma^2, p the effective number of
    # parameters at each lam (docs/method.md, "The discrepancy's degrees of freedom"); False: n sigma^2
    discrepancy_dof: bool = True
    # The next phase trusts the state this phase carries (no start-state correction) only if this
    # phase's misfit is within this many noise energies: a sleepers fit meets its noise, so one
    # that does not has the wrong state or track behind it. (CE's is ce.retry_factor, 3: the
    # template rarely meets its noise.) Measured: the full bogie with the sensor at the frame
    # centre 4.64 / 11.28 / 3.22 % -> 2.26 / 4.20 / 1.65 % on field-like 7, 13, 14 (at 3).
    trusted_misfit: float = 1.2
    lambda_min: float = 1.0e-4  # range of lam tried per iteration, relative to mean diag(J^T J)
    lambda_max: float = 10.0
    lambda_count: int = 11
    max_iterations: int = 8
    step_tol: float = 1.0e-4  # stop when no ln k moves by more than this
    fd_step: float = 1.0e-3  # finite-difference step in ln k for the Jacobian
    # Phase 1 has no profile behind it: the start level is the best of this many uniform
    # profiles, log-spaced from 0.25 to 4 times ce.D_mean, simulated as one batch.
    start_levels: int = 9
    # The published standard deviation is the Gauss-Newton posterior's times this factor, with
    # the vehicle and model-error terms below added. With the model converged in its step
    # (integrator.substeps 2) the raw posterior plus those terms already puts 68 % of the true
    # values inside +-1 sigma over two held-out profiles (field-like seeds 11 and 12, 75 m,
    # 120 km/h, 3 % noise, converged truth; not evaluation cases; benchmarks/calibrate_std.py):
    # the bisection gives 0.80, and a factor below 1 would claim the data say more than the
    # noise lets them, so it stays at 1. (4.44 with one step per sample: the 2.8 % ripple error
    # put a level bias into every phase that the posterior does not see.)
    std_inflation: float = 1.0
    # Relative standard deviation of each vehicle property (masses, suspension and contact
    # stiffnesses, dampings) as the inference model knows it. Its effect on each sleeper is
    # propagated linearly (du/dtheta = -H^-1 J^T J_theta, one extra simulation per property) and
    # added to the published variance, since the noise posterior knows nothing of a wrong vehicle.
    # 3 % is the smaller of the paper's Section 4.5 levels, a typical data-sheet tolerance; 0 off.
    vehicle_uncertainty: float = 0.03
    # Relative std of the two-layer track's pad stiffness and sleeper mass, propagated the same way
    # (two more runs per phase); 0 off, as the pad is either calibrated (`tsma calibrate --free
    # pad_stiffness`) or taken as configured (docs/method.md, "The two-layer track").
    track_uncertainty: float = 0.0
    # Relative error of the amplitude of the inference model's sleeper-passing ripple: against the
    # converged reference almost all of the model's error is there (with 2 steps per sample 0.69-0.73 %
    # small at 120-160 km/h, 0.31 % large at 80 km/h; 2.8-3.0 % with one step; docs/method.md, "The
    # converged model", benchmarks/bench_model.py). It is propagated into the published standard
    # deviation like a vehicle property, not used in the fit; 0 trusts the model exactly.
    model_error: float = 0.0075
    # With a track map's prior (map_prior, tsma replay --map-prior): the map's sigma of ln k is
    # taken this many times wider, for what a single pass's model and frame add to it (the change
    # test's z is against it: inference/map_prior.py, docs/evaluation.md).
    map_inflation: float = 1.0
    # run: offline (tsma replay), on rail the phases find smooth, profile.csv is the support solved
    # along the whole run (trackmap/run_support.py: study 4.2c's starts 3.1-9.4 % -> 1.4-2.4 %); phase:
    # the phases' profile, as the train publishes it live
    smoother: str = "run"


@dataclass(frozen=True)
class Phases:
    """Phase stepping (Section 3.3)."""

    known: int = 15
    kept: int = 15
    lookahead: int = 15
    # Sleepers of the look-ahead the vehicle also crosses for the objective (our choice, see
    # docs/method.md): the bogie answers a change of stiffness over the next ~5 m, so a window over
    # the kept sleepers alone never sees most of the response to its own last sleepers.
    window_extra: int = 7
    # Every solver's objective is minimised over a correction of the bogie and wheelset start state
    # as well (inference/initial_state.py), unless the state was carried from a fit to the noise:
    # the carried state is the previous fit's, a recording starts in motion, and an error in either
    # would otherwise be fitted as stiffness. False trusts the start state, as the paper does.
    state_correction: bool = True
    # Each phase estimates where the sleepers are against the odometry (to a fraction of a
    # sleeper) from the phase of the sleeper-passing ripple, and moves the model's positions by it
    # (inference/phases.py, _sleeper_phase). False trusts the odometry to know the sleepers.
    sleeper_phase: bool = True
    # With sleeper_phase False: the sleepers lie this far behind where the odometry puts them (m),
    # a grid known from elsewhere (`tsma calibrate` holds each pass's grid fixed while it moves the
    # vehicle and the track: the grid is a nuisance the evidence does not re-fit)
    grid_shift_m: float = 0.0
    # The sleeper grid tried this far either side (m) over a run's first grid_trial_phases phases of
    # the sleepers solver: each trial is fitted alongside at the main fit's smoothing weight, and the
    # stepper goes on with a trial whose summed objective is lower. On a two-layer track the first
    # phases' grid read from the ripple was 4-15 mm off (its phase moves with the level: a level and
    # a grid that explain one phase equally well), and every later phase kept that level. 0 off.
    grid_trial_m: float = 0.005
    grid_trial_phases: int = 3
    max_gap_samples: int = 5  # an IMU gap longer than this inside a phase skips the phase
    min_speed: float = 1.0  # m/s; below this no inference
    # Stamps that jump back by more than this (a looped bag, a restarted clock) start a new run;
    # smaller steps back are samples out of order, and are sorted.
    new_run_after_s: float = 1.0
    # The moving load follows the measured chainage sample by sample, so the model itself takes
    # any speed history; but the paper's method and our studies are at constant speed, and a
    # phase whose speed changes by more than this fraction (e.g. hard braking) is skipped.
    max_speed_change: float = 0.2
    # Odometry is interpolated between messages; a phase with a longer silence is skipped.
    max_odom_gap_s: float = 0.5
    # The sleepers solver's fixed-lag smoother (inference/belief.py): a sleeper is final this many
    # phases after the phase that kept it, each later phase's data revising it (and the level it
    # shares with its neighbours) until then; 0 makes each phase's kept sleepers final at once.
    # 0 by measurement (docs/evaluation.md, "The smoother's lag"): lags 1 and 2 were no more
    # accurate on converged truth, and their sigma covered the truth half as often.
    lag: int = 0
    # Live, a phase must be solved before the next one is due: its solver gets the train's time over
    # one phase less this fraction (for recording, publishing and the rest of the computer's work),
    # and returns its best so far when that runs out (phases.csv's reason says how far it got).
    deadline_margin: float = 0.25
    # The work one phase may do, in runs of its own objective on the inference model (model steps
    # counted by simulation.WorkMeter, the same on every machine and in every replay): its fit (and
    # on uneven rail the level's exact responses and refit) always runs; a refit on a moved grid and
    # the grid trials only within what is left, each one left out said in phases.csv
    # (inference/budget.py). 400 holds the trials of a run's first phase on smooth rail (measured
    # 295 runs; a later phase 50-105, one on uneven rail 280-450): docs/performance.md.
    work_budget: float = 400.0
    # False gives live phases no deadline (a bag fed faster than real time, or a test comparing
    # live with offline phase for phase: offline there is none).
    deadline: bool = True

    @property
    def model_sleepers(self) -> int:
        return self.known + self.kept + self.lookahead

    @property
    def fitted(self) -> int:
        return self.kept + self.lookahead


@dataclass(frozen=True)
class TrackMap:
    """The track map's belief between passes (trackmap/belief.py): `tsma map solve --config`."""

    # Between passes each sleeper's ln k walks at random by this sd per square root of a day (our
    # choice: 10 % over a year at 1 sigma, a ballast bed's slow settling), the rail's level by
    # level_drift m (1 mm a year). A faster change (a void, tamping) is the innovation's to find.
    stiffness_drift: float = 0.005
    level_drift: float = 5e-5


@dataclass(frozen=True)
class Geometry:
    """The run's loaded level and its grading (trackmap/run_level.py, inference/quality.py)."""

    # The level the node publishes live (/tsma/geometry) and stiffness.mcap records is the half
    # bogie's Kalman smoother on the vehicle above its wheelset (inference/level_smoother.py), final
    # lag_m behind the newest data, unless phase (the full bogie's is its phases': its smoother costs
    # 74 ms a phase). geometry.csv: run, on rail a replay finds uneven, the Kalman smoother over the
    # whole run (either vehicle); lag, the live level's final rows; phase, the phases' levels
    # stitched by height.
    smoother: str = "run"
    # m: the live level is final this far behind the newest data; the rows nearer the train are
    # published as they stand, and revised. D1 error over the truth's on 260 m runs (x0.5 rail, half
    # bogie; benchmarks/bench_level_smoother.py): 0.22-0.42 at 41 m, 0.18-0.39 at 80 m, 0.13-0.29 at
    # 120 m, 0.02-0.28 over the whole run; one phase (8 m) left 75 m runs 0.37-1.8 off. The backward
    # pass over it costs 14 ms a phase at 120 m.
    lag_m: float = 120.0
    segment_m: float = 200.0  # quality.csv's segments (EN 13848-6 grades 200 m)


@dataclass(frozen=True)
class Config:
    vehicle: Vehicle = field(default_factory=Vehicle)
    track: Track = field(default_factory=Track)
    integrator: Integrator = field(default_factory=Integrator)
    ce: CrossEntropy = field(default_factory=CrossEntropy)
    sleepers: Sleepers = field(default_factory=Sleepers)
    phases: Phases = field(default_factory=Phases)
    map: TrackMap = field(default_factory=TrackMap)
    geometry: Geometry = field(default_factory=Geometry)

    def replace(self, **sections: Any) -> Config:
        """Return a copy with some fields of some sections changed: replace(ce={'population': 50})."""
        changes = {}
        for name, values in sections.items():
            changes[name] = dataclasses.replace(getattr(self, name), **values)
        return dataclasses.replace(self, **changes)


class ConfigError(ValueError):
    """A configuration value or file a user gave is invalid."""


def validate(cfg: Config) -> None:
    """Raise ConfigError for the first value out of its range."""
    for section in fields(cfg):
        obj = getattr(cfg, section.name)
        for f in fields(obj):
            v = getattr(obj, f.name)
            if isinstance(v, (int, float)) and v != v:
                raise ConfigError(f"{section.name}.{f.name} is NaN")
    positive = [
        ("vehicle", "mc"), ("vehicle", "mb"), ("vehicle", "mw"), ("vehicle", "kp"),
        ("vehicle", "ks"), ("vehicle", "kH"), ("track", "E"), ("track", "I_single"),
        ("track", "mu_single"), ("track", "sleeper_spacing"), ("track", "elements_per_bay"),
        ("integrator", "dt"), ("integrator", "substeps"),
        ("ce", "population"), ("ce", "elite"), ("ce", "A_std"), ("ce", "B_std"), ("ce", "C_std"),
        ("ce", "D_mean"), ("ce", "B_min"), ("ce", "k_floor"), ("ce", "tol"),
        ("ce", "max_generations"), ("ce", "max_runs"), ("phases", "known"), ("phases", "kept"),
        ("phases", "lookahead"), ("phases", "new_run_after_s"), ("phases", "max_speed_change"),
        ("phases", "max_odom_gap_s"),
    ]
    for sec, name in positive:
        if not getattr(getattr(cfg, sec), name) > 0:
            raise ConfigError(f"{sec}.{name} must be > 0, got {getattr(getattr(cfg, sec), name)}")
    tr = cfg.track
    if tr.model not in TRACK_MODELS:
        raise ConfigError(f"track.model must be one of {', '.join(TRACK_MODELS)}, got '{tr.model}'")
    if tr.irregularity not in IRREGULARITY_MODELS:
        raise ConfigError(f"track.irregularity must be one of {', '.join(IRREGULARITY_MODELS)}, "
                          f"got '{tr.irregularity}'")
    if cfg.sleepers.smoother not in ("run", "phase"):
        raise ConfigError(f"sleepers.smoother must be run or phase, got '{cfg.sleepers.smoother}'")
    if cfg.geometry.smoother not in ("run", "lag", "phase"):
        raise ConfigError(f"geometry.smoother must be run, lag or phase, got '{cfg.geometry.smoother}'")
    if not cfg.geometry.lag_m > 0:
        raise ConfigError(f"geometry.lag_m must be positive, got {cfg.geometry.lag_m}")
    if not cfg.geometry.segment_m > 0:
        raise ConfigError(f"geometry.segment_m must be positive, got {cfg.geometry.segment_m}")
    if not (math.isfinite(tr.irregularity_scale) and tr.irregularity_scale > 0):
        raise ConfigError(f"track.irregularity_scale must be positive and finite, got {tr.irregularity_scale}")
    for name in ("pad_stiffness", "sleeper_mass"):
        if not (math.isfinite(getattr(tr, name)) and getattr(tr, name) > 0):
            raise ConfigError(f"track.{name} must be positive and finite, got {getattr(tr, name)}")
    if not (math.isfinite(tr.pad_damping) and tr.pad_damping >= 0):
        raise ConfigError(f"track.pad_damping must be >= 0 and finite, got {tr.pad_damping}")
    lin = cfg.integrator.linearisation_substeps
    if not 0 <= lin <= cfg.integrator.substeps:
        raise ConfigError(f"integrator.linearisation_substeps must be 0..substeps ({cfg.integrator.substeps}), "
                          f"got {lin}")
    for sec, name in [("vehicle", "cp"), ("vehicle", "cs"), ("track", "support_damping"),
                      ("ce", "D_std"), ("ce", "baseline_drift"), ("ce", "feature_significance"),
                      ("phases", "max_gap_samples"), ("phases", "min_speed"),
                      ("phases", "window_extra"), ("phases", "lag"), ("map", "stiffness_drift"),
                      ("map", "level_drift"), ("geometry", "segment_m")]:
        if getattr(getattr(cfg, sec), name) < 0:
            raise ConfigError(f"{sec}.{name} must be >= 0")
    if cfg.phases.grid_trial_m < 0 or cfg.phases.grid_trial_phases < 0:
        raise ConfigError("phases.grid_trial_m and phases.grid_trial_phases must be >= 0")
    if cfg.phases.window_extra > cfg.phases.lookahead - 6:
        raise ConfigError("phases.window_extra must leave at least 6 sleepers of rail ahead of the wheel")
    if not cfg.phases.work_budget > 0:
        raise ConfigError(f"phases.work_budget must be > 0, got {cfg.phases.work_budget}")
    if not 0 <= cfg.phases.deadline_margin < 1:
        raise ConfigError(f"phases.deadline_margin must be in [0, 1), got {cfg.phases.deadline_margin}")
    if cfg.ce.elite > cfg.ce.population:
        raise ConfigError(f"ce.elite ({cfg.ce.elite}) must not exceed ce.population ({cfg.ce.population})")
    if cfg.ce.elite < 2:
        raise ConfigError("ce.elite must be at least 2 (its spread gives the next std)")
    if not 0 < cfg.ce.smoothing <= 1:
        raise ConfigError("ce.smoothing must be in (0, 1]")
    sl = cfg.sleepers
    if sl.penalty not in ("huber", "tv", "quadratic"):
        raise ConfigError(f"sleepers.penalty must be huber, tv or quadratic, got '{sl.penalty}'")
    for name in ("huber_delta", "discrepancy", "trusted_misfit", "lambda_min", "lambda_max", "lambda_count",
                 "max_iterations",
                 "step_tol", "fd_step", "start_levels", "std_inflation"):
        if not getattr(sl, name) > 0:
            raise ConfigError(f"sleepers.{name} must be > 0, got {getattr(sl, name)}")
    if not 0 <= sl.model_error < 0.5:
        raise ConfigError(f"sleepers.model_error must be in [0, 0.5), got {sl.model_error}")
    if not 0 <= sl.track_uncertainty < 1:
        raise ConfigError(f"sleepers.track_uncertainty must be in [0, 1), got {sl.track_uncertainty}")
    if not 0 <= sl.vehicle_uncertainty < 0.5:
        raise ConfigError(f"sleepers.vehicle_uncertainty must be in [0, 0.5), got {sl.vehicle_uncertainty}")
    if sl.lambda_max < sl.lambda_min:
        raise ConfigError("sleepers.lambda_max must be >= sleepers.lambda_min")
    v = cfg.vehicle
    if v.model not in VEHICLE_MODELS:
        raise ConfigError(f"vehicle.model must be one of {', '.join(VEHICLE_MODELS)}, got '{v.model}'")
    if v.model == "bogie":
        if not v.wheelbase > 0:
            raise ConfigError(f"vehicle.wheelbase must be > 0, got {v.wheelbase:g}")
        known_m = cfg.phases.known * cfg.track.sleeper_spacing
        if v.wheelbase >= known_m - 1.0:
            raise ConfigError(f"vehicle.wheelbase {v.wheelbase:g} m leaves the trailing wheelset off the phase's "
                              f"known section ({known_m:g} m of rail behind the leading one, 1 m kept clear)")
        if abs(v.sensor_x) > v.wheelbase / 2 + 0.5:
            raise ConfigError(f"vehicle.sensor_x {v.sensor_x:g} m is outside the bogie frame "
                              f"(|x| <= wheelbase/2 + 0.5 = {v.wheelbase / 2 + 0.5:g} m)")
        if not v.frame_pitch_inertia > 0:
            raise ConfigError(f"vehicle.frame_pitch_inertia must be > 0, got {v.frame_pitch_inertia:g}")
    if cfg.integrator.scheme not in INTEGRATION_SCHEMES:
        raise ConfigError(f"integrator.scheme must be one of {', '.join(INTEGRATION_SCHEMES)}, "
                          f"got '{cfg.integrator.scheme}'")
    if not cfg.integrator.theta >= 1.37:
        raise ConfigError("integrator.theta must be >= 1.37 for unconditional stability")


def make_config(overrides: dict[str, dict[str, Any]] | None = None) -> Config:
    """Build a validated Config from {section: {field: value}}; unknown keys are errors."""
    cfg = Config()
    overrides = overrides or {}
    sections = {f.name: f for f in fields(cfg)}
    changes: dict[str, dict[str, Any]] = {}
    for sec, values in overrides.items():
        if sec not in sections:
            raise ConfigError(f"unknown config section '{sec}' (known: {', '.join(sections)})")
        if not isinstance(values, dict):
            raise ConfigError(f"config section '{sec}' must be a mapping")
        obj = getattr(cfg, sec)
        known = {f.name: f for f in fields(obj)}
        for key, value in values.items():
            if key not in known:
                raise ConfigError(f"unknown config key '{sec}.{key}'")
            default = getattr(obj, key)
            if isinstance(default, bool) and not isinstance(value, bool):
                raise ConfigError(f"{sec}.{key} must be true or false, got {value!r}")
            try:
                value = type(default)(value)
            except (TypeError, ValueError):
                raise ConfigError(f"{sec}.{key} must be a {type(default).__name__}, got {value!r}") from None
            changes.setdefault(sec, {})[key] = value
    cfg = cfg.replace(**changes)
    validate(cfg)
    return cfg


def _read_yaml(path: str | Path, what: str) -> dict:
    """A YAML file's mapping of sections, or one ConfigError line."""
    import yaml

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{what} not found: {p}")
    try:
        data = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{what} {p} is not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {p} must hold a mapping of sections")
    return data


def load_config(path: str | Path | None) -> Config:
    """Load a YAML file of {section: {field: value}}; None gives the defaults."""
    if path is None:
        return make_config()
    return make_config(_read_yaml(path, "config file"))


def calibration_sections(path: str | Path) -> dict[str, dict[str, Any]]:
    """What a `tsma calibrate` file holds: its ``vehicle`` section and, when the pad or the sleeper
    mass was calibrated, those keys of its ``track`` section; checked."""
    data = _read_yaml(path, "vehicle file")
    out = {"vehicle": vehicle_section(path)}
    track = data.get("track")
    if track is not None:
        if not isinstance(track, dict):
            raise ConfigError(f"vehicle file {path}: 'track' must be a mapping")
        extra = sorted(set(track) - set(TRACK_PROPERTIES))
        if extra:
            raise ConfigError(f"vehicle file {path}: track keys {', '.join(extra)} are not calibrated properties "
                              f"(known: {', '.join(TRACK_PROPERTIES)})")
        make_config({"track": track})
        out["track"] = dict(track)
    return out


def vehicle_section(path: str | Path) -> dict[str, Any]:
    """The ``vehicle`` section of a YAML config file (what `tsma calibrate` writes), checked."""
    data = _read_yaml(path, "vehicle file")
    if not isinstance(data.get("vehicle"), dict):
        raise ConfigError(f"vehicle file {path} has no 'vehicle' section")
    make_config({"vehicle": data["vehicle"]})  # its values must be valid on their own
    return dict(data["vehicle"])
