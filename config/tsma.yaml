tsma_node:
  ros__parameters:
    imu_topic: "/bogie/imu"  # bogie accelerometer topic (sensor_msgs/Imu)
    odom_topic: "/odom"  # odometry topic (nav_msgs/Odometry), x = chainage
    imu_frame: ""  # accept IMU samples of this frame only ('' accepts any)
    output_dir: "tsma_out"  # folder for profile.csv, phases.csv and stiffness.mcap
    solver: "ce"  # inference solver: ce (the paper's cross-entropy), lsq (least squares on the template, CE fallback) or sleepers (one stiffness per sleeper, regularised Gauss-Newton)
    seed: 0  # random seed of the CE sampling (per phase: [seed, phase])
    backlog: 4  # pending phases kept when inference falls behind; the oldest is dropped
    degrade_backlog: 2  # pending phases at which a phase gets the cheaper solve instead of the full one (0: never)
    profile_window_m: 2000.0  # /tsma/profile and the node's memory hold the sleepers within this many metres of the latest (the files keep all)
    profile_record_s: 60.0  # record /tsma/profile into stiffness.mcap at most once per this many seconds (and at stop)
    soft_spot_fraction: 0.7  # a sleeper below this fraction of the local median is a soft spot
    map_db: ""  # ingest each inferred phase into this track map (SQLite: tsma_map.sqlite; '' off)
    track_id: ""  # the track the node's passes belong to (with map_db)
    vehicle_id: ""  # this vehicle's id, recorded with its passes in the track map
    pass_spool: ""  # write each pass's measurements for the track map into this folder, a segment of 10 phases per file (`tsma map ingest` takes them in; '' off)
    map_prior: ""  # a track map's prior for this route (`tsma map export --prior`): each phase is checked against it, changes go to /tsma/alerts; needs the sleepers solver ('' off; a prior that cannot be used: one WARN, and the node runs without it)
    vehicle_file: ""  # a YAML with a vehicle section (what `tsma calibrate` writes; a track section too when the pad or sleeper mass was calibrated); its values take the place of the vehicle.* (and those track.*) parameters ('' uses them)
    poll_period: 0.05  # seconds between checks for a complete phase
    vehicle:
      mc: 13400.0  # quarter of the carriage body mass, kg (Table 1)
      mb: 1600.0  # half the bogie frame mass, kg
      mw: 2000.0  # wheelset mass, kg
      cp: 20000.0  # primary suspension damping, Ns/m
      cs: 5000.0  # secondary suspension damping, Ns/m
      kp: 610000.0  # primary suspension stiffness, N/m
      ks: 1050000.0  # secondary suspension stiffness, N/m
      kH: 1400000000.0  # constant Hertzian contact stiffness, N/m
      model: "half_bogie"  # half_bogie (the paper's: one wheelset) or bogie (two wheelsets under a pitching frame)
      wheelbase: 3.0  # bogie: distance between its wheelsets, m
      frame_pitch_inertia: 2400.0  # bogie: pitch inertia of the frame, kg m^2
      sensor_x: 0.0  # bogie: accelerometer position from the frame centre, m, positive toward the leading wheelset
      calibration: ""  # id of the calibration the vehicle values come from ('' for Table 1's), recorded per phase
    track:
      E: 205900000000.0  # rail Young's modulus, N/m^2 (Table 2)
      I_single: 3.217e-05  # second moment of area of one rail, m^4 (doubled for the planar model)
      mu_single: 60.64  # mass per length of one rail, kg/m (doubled for the planar model)
      sleeper_spacing: 0.545  # sleeper spacing Ls, m
      sleeper_offset: 0.0  # chainage of sleeper 0, m
      support_damping: 100000.0  # viscous damping per sleeper support, both rails, Ns/m (two_layer: the substructure's)
      elements_per_bay: 2  # Euler-Bernoulli elements per sleeper bay of the inference model (1 is the paper's)
      load_point_flexibility: true  # add the rail's clamped-span deflection under the wheel inside an element
      model: "two_layer"  # two_layer (railpad, sleeper mass, substructure) or single_layer (the paper's one spring)
      pad_stiffness: 600000000.0  # two_layer: railpad stiffness of one sleeper's two rail seats together, N/m
      pad_damping: 50000.0  # two_layer: railpad damping of one sleeper's two rail seats together, Ns/m
      sleeper_mass: 300.0  # two_layer: mass of one sleeper, kg
      irregularity: "auto"  # the rail's unevenness: auto (its amplitude read from the data), none, low or high (the German track spectra)
      irregularity_scale: 1.0  # the unevenness's amplitude relative to its spectrum's (auto: where the data cannot tell it)
    integrator:
      dt: 0.001  # sample period of the model's output, s (the IMU grid)
      substeps: 2  # integration steps per sample
      linearisation_substeps: 1  # steps per sample of the cheaper model the solvers linearise and screen on, re-anchored to the model at each iterate (0: substeps)
      scheme: "newmark"  # time integration: newmark (average acceleration) or wilson (Wilson-theta, the paper's)
      theta: 1.420815  # Wilson-theta parameter (>= 1.37 for unconditional stability; wilson only)
    ce:
      population: 100  # cross-entropy population per generation
      elite: 10  # elite size that updates the sampling distribution
      A_mean: 0.0  # ce setting A_mean (see docs/method.md)
      A_std: 25.0  # ce setting A_std (see docs/method.md)
      B_mean: 2.5  # ce setting B_mean (see docs/method.md)
      B_std: 5.0  # ce setting B_std (see docs/method.md)
      C_mean: 0.0  # ce setting C_mean (see docs/method.md)
      C_std: 100000000.0  # ce setting C_std (see docs/method.md)
      D_mean: 60000000.0  # ce setting D_mean (see docs/method.md)
      D_std: 20000000.0  # ce setting D_std (see docs/method.md)
      baseline_drift: 0.0  # relative prior std of later phases' baseline around phase 1's (0: fixed)
      feature_significance: 10.0  # objective gain (noise variances) a fitted change must bring to be kept
      B_min: 0.3  # ce setting B_min (see docs/method.md)
      k_floor: 1000000.0  # ce setting k_floor (see docs/method.md)
      smoothing: 0.8  # ce setting smoothing (see docs/method.md)
      tol: 0.001  # ce setting tol (see docs/method.md)
      max_generations: 60  # generation limit of one CE run
      agree_tol: 0.05  # ce setting agree_tol (see docs/method.md)
      agree_objective: 0.02  # ce setting agree_objective (see docs/method.md)
      max_runs: 5  # restart limit while waiting for two runs to agree
      retry_factor: 3.0  # retry a phase whose objective stays above this many noise floors
      max_retries: 1  # retries of a phase whose fit stays far above the noise floor
      surrogate: true  # score CE's population on the linearised forward model, re-centred on the simulation
      surrogate_iterations: 6  # linearisations per phase at most (ce.surrogate)
      carry_change: true  # also fit later phases on a baseline continuing the previous change; the better fit wins
      hanging_start: 0.75  # ce setting hanging_start (see docs/method.md)
      lsq_quick_steps: 6  # lsq: trust-region steps on the previous change before the full search
    sleepers:
      penalty: "huber"  # regulariser on neighbouring ln k differences: huber, tv or quadratic
      huber_delta: 0.05  # Huber corner in ln k difference: larger jumps are penalised linearly (edges kept)
      discrepancy: 1.0  # target data misfit in expected noise energies (discrepancy principle)
      discrepancy_dof: true  # aim the misfit at (n - p) noise variances, p the fit's effective parameters
      trusted_misfit: 1.2  # a carried state is trusted (not corrected) only below this misfit, in noise energies
      lambda_min: 0.0001  # smallest regularisation weight tried, relative to mean diag(J^T J)
      lambda_max: 10.0  # largest regularisation weight tried, relative to mean diag(J^T J)
      lambda_count: 11  # regularisation weights tried per Gauss-Newton iteration (one batch)
      max_iterations: 8  # Gauss-Newton iteration limit per phase
      step_tol: 0.0001  # stop when no ln k moves by more than this
      fd_step: 0.001  # finite-difference step in ln k for the batched Jacobian
      start_levels: 9  # uniform start profiles tried in the first phase
      std_inflation: 1.0  # published std = posterior std x this (calibrated on held-out profiles)
      vehicle_uncertainty: 0.03  # relative std of each vehicle property, propagated into the published std (0 off)
      track_uncertainty: 0.0  # relative std of the pad stiffness and sleeper mass, propagated likewise (0 off)
      model_error: 0.0075  # relative error of the model's sleeper-passing ripple, propagated into the published std
      map_inflation: 1.0  # sleepers setting map_inflation (see docs/method.md)
      smoother: "run"  # offline only (tsma replay): run solves the support along the whole run on smooth rail; phase keeps the phases' profile, as published live
    phases:
      known: 15  # sleepers behind the fitted section, from earlier phases
      kept: 15  # sleepers kept per phase (the step)
      lookahead: 15  # fitted sleepers beyond the kept ones
      window_extra: 7  # look-ahead sleepers also crossed for the objective
      state_correction: true  # correct the bogie and wheelset start state, unless carried from a fit to the noise
      sleeper_phase: true  # estimate where the sleepers are against the odometry from the sleeper-passing ripple
      grid_shift_m: 0.0  # with sleeper_phase false: the sleepers lie this far behind the odometry's grid, m
      grid_trial_m: 0.005  # sleepers: the grid also tried this far either side over a run's first phases, m (0 off)
      grid_trial_phases: 3  # sleepers: the phases of a run the grid trials last
      max_gap_samples: 5  # longest IMU dropout (samples) inside a phase before it is skipped
      min_speed: 1.0  # no inference below this speed, m/s
      new_run_after_s: 1.0  # stamps jumping back by more than this (s) start a new run (a looped bag)
      max_speed_change: 0.2  # skip a phase whose speed changes by more than this fraction
      max_odom_gap_s: 0.5  # skip a phase with an odometry silence longer than this, s
      lag: 0  # smoother lag: a sleeper is final (published) this many phases after the phase that kept it
      deadline_margin: 0.25  # fraction of the train's time over a phase kept back from the solver's deadline
      work_budget: 400.0  # a phase's work in runs of its objective: grid refits and trials only within it
      deadline: true  # live phases must be solved before the next is due (false: no deadline, as offline)
