"""The node's parameters: names, defaults, descriptions and ranges, derived from the Config sections.

No ROS imports here, so config/tsma.yaml can be generated and checked without rclpy.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from .config import Config

SECTIONS = ("vehicle", "track", "integrator", "ce", "sleepers", "phases")
SIGNED = {"track.sleeper_offset", "phases.grid_shift_m", "ce.A_mean", "ce.C_mean", "vehicle.sensor_x"}

DESCRIPTIONS = {
    "vehicle.mc": "quarter of the carriage body mass, kg (Table 1)",
    "vehicle.mb": "half the bogie frame mass, kg",
    "vehicle.mw": "wheelset mass, kg",
    "vehicle.cp": "primary suspension damping, Ns/m",
    "vehicle.cs": "secondary suspension damping, Ns/m",
    "vehicle.kp": "primary suspension stiffness, N/m",
    "vehicle.ks": "secondary suspension stiffness, N/m",
    "vehicle.kH": "constant Hertzian contact stiffness, N/m",
    "vehicle.model": "half_bogie (the paper's: one wheelset) or bogie (two wheelsets under a pitching frame)",
    "vehicle.wheelbase": "bogie: distance between its wheelsets, m",
    "vehicle.frame_pitch_inertia": "bogie: pitch inertia of the frame, kg m^2",
    "vehicle.sensor_x": "bogie: accelerometer position from the frame centre, m, positive toward the leading wheelset",
    "vehicle.calibration": "id of the calibration the vehicle values come from ('' for Table 1's), recorded per phase",
    "track.E": "rail Young's modulus, N/m^2 (Table 2)",
    "track.I_single": "second moment of area of one rail, m^4 (doubled for the planar model)",
    "track.mu_single": "mass per length of one rail, kg/m (doubled for the planar model)",
    "track.sleeper_spacing": "sleeper spacing Ls, m",
    "track.sleeper_offset": "chainage of sleeper 0, m",
    "track.support_damping": "viscous damping per sleeper support, both rails, Ns/m (two_layer: the substructure's)",
    "track.elements_per_bay": "Euler-Bernoulli elements per sleeper bay of the inference model (1 is the paper's)",
    "track.load_point_flexibility": "add the rail's clamped-span deflection under the wheel inside an element",
    "track.model": "two_layer (railpad, sleeper mass, substructure) or single_layer (the paper's one spring)",
    "track.pad_stiffness": "two_layer: railpad stiffness of one sleeper's two rail seats together, N/m",
    "track.pad_damping": "two_layer: railpad damping of one sleeper's two rail seats together, Ns/m",
    "track.sleeper_mass": "two_layer: mass of one sleeper, kg",
    "track.irregularity": "the rail's unevenness: auto (its amplitude read from the data), none, low or high (the "
                          "German track spectra)",
    "track.irregularity_scale": "the unevenness's amplitude relative to its spectrum's (auto: where the data cannot "
                                "tell it)",
    "integrator.dt": "sample period of the model's output, s (the IMU grid)",
    "integrator.substeps": "integration steps per sample",
    "integrator.linearisation_substeps": ("steps per sample of the cheaper model the solvers linearise and screen "
                                          "on, re-anchored to the model at each iterate (0: substeps)"),
    "integrator.scheme": "time integration: newmark (average acceleration) or wilson (Wilson-theta, the paper's)",
    "integrator.theta": "Wilson-theta parameter (>= 1.37 for unconditional stability; wilson only)",
    "ce.population": "cross-entropy population per generation",
    "ce.elite": "elite size that updates the sampling distribution",
    "ce.max_generations": "generation limit of one CE run",
    "ce.max_runs": "restart limit while waiting for two runs to agree",
    "ce.max_retries": "retries of a phase whose fit stays far above the noise floor",
    "ce.baseline_drift": "relative prior std of later phases' baseline around phase 1's (0: fixed)",
    "ce.feature_significance": "objective gain (noise variances) a fitted change must bring to be kept",
    "ce.surrogate": "score CE's population on the linearised forward model, re-centred on the simulation",
    "ce.surrogate_iterations": "linearisations per phase at most (ce.surrogate)",
    "phases.sleeper_phase": "estimate where the sleepers are against the odometry from the sleeper-passing ripple",
    "phases.grid_shift_m": "with sleeper_phase false: the sleepers lie this far behind the odometry's grid, m",
    "phases.grid_trial_m": "sleepers: the grid also tried this far either side over a run's first phases, m (0 off)",
    "phases.grid_trial_phases": "sleepers: the phases of a run the grid trials last",
    "phases.state_correction": "correct the bogie and wheelset start state, unless carried from a fit to the noise",
    "ce.carry_change": "also fit later phases on a baseline continuing the previous change; the better fit wins",
    "ce.lsq_quick_steps": "lsq: trust-region steps on the previous change before the full search",
    "ce.retry_factor": "retry a phase whose objective stays above this many noise floors",
    "sleepers.penalty": "regulariser on neighbouring ln k differences: huber, tv or quadratic",
    "sleepers.huber_delta": "Huber corner in ln k difference: larger jumps are penalised linearly (edges kept)",
    "sleepers.discrepancy": "target data misfit in expected noise energies (discrepancy principle)",
    "sleepers.discrepancy_dof": "aim the misfit at (n - p) noise variances, p the fit's effective parameters",
    "sleepers.trusted_misfit": "a carried state is trusted (not corrected) only below this misfit, in noise energies",
    "sleepers.lambda_min": "smallest regularisation weight tried, relative to mean diag(J^T J)",
    "sleepers.lambda_max": "largest regularisation weight tried, relative to mean diag(J^T J)",
    "sleepers.lambda_count": "regularisation weights tried per Gauss-Newton iteration (one batch)",
    "sleepers.max_iterations": "Gauss-Newton iteration limit per phase",
    "sleepers.step_tol": "stop when no ln k moves by more than this",
    "sleepers.fd_step": "finite-difference step in ln k for the batched Jacobian",
    "sleepers.std_inflation": "published std = posterior std x this (calibrated on held-out profiles)",
    "sleepers.vehicle_uncertainty": "relative std of each vehicle property, propagated into the published std (0 off)",
    "sleepers.track_uncertainty": "relative std of the pad stiffness and sleeper mass, propagated likewise (0 off)",
    "sleepers.model_error": "relative error of the model's sleeper-passing ripple, propagated into the published std",
    "sleepers.start_levels": "uniform start profiles tried in the first phase",
    "sleepers.smoother": "offline only (tsma replay): run solves the support along the whole run on "
                         "smooth rail; phase keeps the phases' profile, as published live",
    "phases.known": "sleepers behind the fitted section, from earlier phases",
    "phases.kept": "sleepers kept per phase (the step)",
    "phases.lookahead": "fitted sleepers beyond the kept ones",
    "phases.window_extra": "look-ahead sleepers also crossed for the objective",
    "phases.max_gap_samples": "longest IMU dropout (samples) inside a phase before it is skipped",
    "phases.min_speed": "no inference below this speed, m/s",
    "phases.max_speed_change": "skip a phase whose speed changes by more than this fraction",
    "phases.max_odom_gap_s": "skip a phase with an odometry silence longer than this, s",
    "phases.lag": "smoother lag: a sleeper is final (published) this many phases after the phase that kept it",
    "phases.deadline_margin": "fraction of the train's time over a phase kept back from the solver's deadline",
    "phases.work_budget": "a phase's work in runs of its objective: grid refits and trials only within it",
    "phases.deadline": "live phases must be solved before the next is due (false: no deadline, as offline)",
    "phases.new_run_after_s": "stamps jumping back by more than this (s) start a new run (a looped bag)",
}


@dataclass(frozen=True)
class NodeParam:
    name: str
    default: Any
    description: str
    read_only: bool = True
    min_value: float | None = None
    max_value: float | None = None


def node_params(cfg: Config | None = None) -> list[NodeParam]:
    cfg = cfg or Config()
    out = [
        NodeParam("imu_topic", "/bogie/imu", "bogie accelerometer topic (sensor_msgs/Imu)"),
        NodeParam("odom_topic", "/odom", "odometry topic (nav_msgs/Odometry), x = chainage"),
        NodeParam("imu_frame", "", "accept IMU samples of this frame only ('' accepts any)"),
        NodeParam("output_dir", "tsma_out", "folder for profile.csv, phases.csv and stiffness.mcap"),
        NodeParam("solver", "ce",
                  "inference solver: ce (the paper's cross-entropy), lsq (least squares on the template, CE "
                  "fallback) or sleepers (one stiffness per sleeper, regularised Gauss-Newton)"),
        NodeParam("seed", 0, "random seed of the CE sampling (per phase: [seed, phase])", min_value=0,
                  max_value=2**31 - 1),
        NodeParam("backlog", 4, "pending phases kept when inference falls behind; the oldest is dropped",
                  read_only=False, min_value=1, max_value=1000),
        NodeParam("degrade_backlog", 2, "pending phases at which a phase gets the cheaper solve instead of the full "
                  "one (0: never)", read_only=False, min_value=0, max_value=1000),
        NodeParam("profile_window_m", 2000.0, "/tsma/profile and the node's memory hold the sleepers within this "
                  "many metres of the latest (the files keep all)", min_value=10.0, max_value=1.0e6),
        NodeParam("profile_record_s", 60.0, "record /tsma/profile into stiffness.mcap at most once per this many "
                  "seconds (and at stop)", min_value=0.0, max_value=86400.0),
        NodeParam("soft_spot_fraction", 0.7, "a sleeper below this fraction of the local median is a soft spot",
                  read_only=False, min_value=0.05, max_value=1.0),
        NodeParam("map_db", "", "ingest each inferred phase into this track map (SQLite: tsma_map.sqlite; '' off)"),
        NodeParam("track_id", "", "the track the node's passes belong to (with map_db)"),
        NodeParam("vehicle_id", "", "this vehicle's id, recorded with its passes in the track map"),
        NodeParam("pass_spool", "", "write each pass's measurements for the track map into this folder, a segment of "
                                    "10 phases per file (`tsma map ingest` takes them in; '' off)"),
        NodeParam("map_prior", "", "a track map's prior for this route (`tsma map export --prior`): each phase is "
                                   "checked against it, changes go to /tsma/alerts; needs the sleepers solver "
                                   "('' off; a prior that cannot be used: one WARN, and the node runs without it)"),
        NodeParam("vehicle_file", "", "a YAML with a vehicle section (what `tsma calibrate` writes; a track section "
                  "too when the pad or sleeper mass was calibrated); its values take the place of the "
                  "vehicle.* (and those track.*) parameters ('' uses them)"),
        NodeParam("poll_period", 0.05, "seconds between checks for a complete phase", min_value=0.001,
                  max_value=10.0),
    ]
    for sec in SECTIONS:
        obj = getattr(cfg, sec)
        for f in dataclasses.fields(obj):
            name = f"{sec}.{f.name}"
            v = getattr(obj, f.name)
            if name in SIGNED or isinstance(v, str):
                lo = None
            else:
                lo = 0.0 if isinstance(v, float) else 0
            out.append(NodeParam(name, v, DESCRIPTIONS.get(name, f"{sec} setting {f.name} (see docs/method.md)"),
                                 min_value=lo))
    return out


def _yaml_value(v: Any) -> str:
    if isinstance(v, str):
        return f'"{v}"'
    if isinstance(v, bool):
        return str(v).lower()
    return repr(v) if isinstance(v, float) else str(v)


def yaml_text(node_name: str = "tsma_node") -> str:
    """config/tsma.yaml: every default in the ros__parameters layout (sections as nested maps)."""
    lines = [f"{node_name}:", "  ros__parameters:"]
    section = None
    for p in node_params():
        if "." in p.name:
            sec, key = p.name.split(".", 1)
            if sec != section:
                lines.append(f"    {sec}:")
                section = sec
            lines.append(f"      {key}: {_yaml_value(p.default)}  # {p.description}")
        else:
            lines.append(f"    {p.name}: {_yaml_value(p.default)}  # {p.description}")
    return "\n".join(lines) + "\n"
