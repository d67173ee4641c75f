# Mallet MPC (VP-STO style), joint QP and the max-speed map. Base frame, mallet
# centre = universal-joint xy. Loaded by airli_ros/core/{vpsto,joint_qp,speed_map}.py.

mpc:
  dt: 0.02                  # [s] control period; the reference is for t + lead + dt
  lead: 0.02                # [s] plans start this long after the tick, where the arm's command in flight ends (= joint_qp.lead)
  n_via: 3                  # [-] via-points per candidate spline
  n_eval: 20                # [-] evaluation points per candidate (bounds, speed, acceleration checks)
  n_candidates: 600         # [-] candidates per tick (braking, nominal and shifted previous best included)
  frac_around_previous: 0.5 # [-] share of sampled candidates perturbing the shifted previous best
  via_std: 0.08             # [m] spread of the smoothness prior over via-points (largest marginal std)
  via_std_previous: 0.02    # [m] spread around the shifted previous best
  speed_frac_lo: 0.6        # [-] sampled final speed, lowest fraction of the planned speed
  speed_frac_hi: 1.0        # [-] sampled final speed, highest fraction
  angle_std: 0.05           # [rad] direction noise of the sampled final velocity
  vel_std_abs: 0.005        # [m/s] additive noise on the sampled final velocity
  vel_std_rel: 0.03         # [-] final-velocity noise around the previous best, relative to its speed
  horizon_frac: 0.2         # [-] share of candidates with a sampled contact time
  horizon_std: 0.04         # [s] spread of the sampled contact time
  t_min: 0.06               # [s] shortest horizon replanned; closer contacts follow the previous plan
  t_max: 3.0                # [s] longest horizon planned
  follow_through: 0.04      # [s] after the contact time the hit goes on at its contact velocity this long
  x_max: 1.45               # [m] mallet x upper bound (our half, reach), base frame
  bound_margin: 0.008       # [m] kept inside the table bounds (rims minus mallet radius, EE bounds)
  v_max: 5.0                # [m/s] Cartesian mallet speed limit
  a_max: 20.0               # [m/s^2] Cartesian mallet acceleration limit
  n_speed_checks: 10        # [-] evaluation points checked against the speed map (the end always)
  map_speed_factor: 0.98    # [-] fraction of the max-speed map allowed along the path
  w_vel: 10.0               # [-] final velocity error weight (error relative to |v_c| + vel_scale)
  vel_scale: 0.1            # [m/s] added to |v_c| when normalising the velocity error
  timing_jitter: 0.01       # [s] contact timing uncertainty: acceleration at contact x this counts as velocity error
  feasible_vel_tol: 0.05    # [-] planned velocity error (relative) a plan reported feasible may have
  w_time: 400.0             # [1/s^2] contact timing error weight
  w_smooth: 0.001           # [s^3/m^2] acceleration energy weight
  w_speed: 5.0              # [s/m] penalty per m/s above the speed limits
  w_acc: 0.2                # [s^2/m] penalty per m/s^2 above the acceleration limit
  w_brake: 50.0             # [-] cost of the braking candidate (wins only when all else costs more)
  a_brake: 8.0              # [m/s^2] deceleration of the braking candidate
  t_brake_min: 0.1          # [s] shortest braking duration
  hold_pos_tol: 0.03        # [m] previous plan still aims at the contact point
  hold_time_tol: 0.06       # [s] previous plan still on time
  start_tol_pos: 0.02       # [m] plan from the last reference when the measurement is this close
  start_tol_vel: 0.3        # [m/s] ... and this close in velocity
  goto_pos_tol: 0.005       # [m] go-to point reached
  goto_vel_tol: 0.05        # [m/s] ... at rest
  goto_t_min: 0.3           # [s] shortest go-to duration
  goto_duration_lo: 0.8     # [-] sampled go-to duration, lowest multiple of the estimate
  goto_duration_hi: 2.0     # [-] sampled go-to duration, highest multiple
  w_goto_time: 1.0          # [1/s] go-to duration weight

joint_qp:
  dt: 0.02                  # [s] step to the commanded state (t + 20 ms)
  theta: 0.5                # [-] weight of the commanded velocity in the step's mean velocity
  lead: 0.02                # [s] the step starts this long after the tick: each command (stamped t + lead) is planned from the end of the one in flight and queued behind it, so a command that arrives up to a period late joins the arm's path without a jump (0: the command starts at the tick)
  w_pos_xy: 1.0             # [-] mallet xy position tracking (residual in m/s)
  w_vel_xy: 0.3             # [-] mallet xy velocity tracking (residual in m/s)
  w_pos_z: 1.0              # [-] EE height hold (residual in m/s)
  w_vel_z: 0.1              # [-] EE vertical velocity toward zero
  w_posture: 0.01           # [-] posture in the null space (residual in rad/s)
  posture_gain: 2.0         # [1/s] posture error to joint velocity
  q_posture: [0.0, 1.5, 0.0, -1.2, 0.0, 1.5, 0.0]   # [rad] reference posture (striker tilted: fast radial strokes); the speed map uses it
  max_pos_error: 0.1        # [m] tracked position error is clipped to this (absurd references stay bounded)
  max_ref_speed: 5.0        # [m/s] tracked reference speed is clipped to this
  w_reg: 1.0e-5             # [-] |x|^2 regularisation
  w_smooth: 1.0e-4          # [-] |x - dq_model|^2 regularisation
  w_brake: 1.0              # [-] |x|^2 weight when braking
  w_slack_hard: 1000000.0    # [1/(m/s)] linear weight of the referee-constraint slack
  w_slack_hard_quad: 10000.0 # [1/(m/s)^2] quadratic weight of the referee-constraint slack
  w_slack_soft: 10.0        # [1/(rad/s)] linear weight of the joint acceleration slack
  w_slack_soft_quad: 10.0   # [1/(rad/s)^2] quadratic weight of the joint acceleration slack
  q_margin: 0.02            # [rad] kept inside 0.95 q_max
  dq_margin: 0.12           # [rad/s] kept inside 0.95 dq_max (the low-level tracking overshoots a little)
  ddq_max: [30.0, 30.0, 40.0, 40.0, 50.0, 60.0, 60.0]   # [rad/s^2] joint acceleration bound (soft)
  ddq_brake: [8.0, 8.0, 10.0, 10.0, 12.0, 15.0, 15.0]   # [rad/s^2] braking deceleration, braking-distance bound
  z_margin: 0.006           # [m] kept inside the EE height band (0.1645 +- 0.02)
  xy_margin: 0.002          # [m] kept inside the EE x/y bounds
  link_z_margin: 0.01       # [m] wrist/elbow kept above link_z_min_base
  start_from_command_tol: 0.15  # [rad] plan from the previous command when the measured q is this close (max over joints; the measurement lags by the joint-state latency)
  linearisation_passes: 2   # [-] re-solves with tightened bounds when the exact FK of the step breaks a bound
  watchdog_timeout: 0.1     # [s] no fresh reference for this long: brake
  eps_abs: 1.0e-8           # [-] proxsuite absolute tolerance
  eps_infeasibility: 1.0e-12  # [-] proxsuite primal/dual infeasibility tolerances (the QP is feasible by construction)
  max_iter: 200             # [-] proxsuite iteration limit
  residual_tol: 1.0e-5      # [-] accept solutions with KKT residuals below this

speed_map:
  x_min: 0.58415            # [m] grid start along x (EE x bound), base frame
  x_max: 1.46185            # [m] grid end along x (mallet inside our half)
  y_abs_max: 0.47085        # [m] grid half-width in y (EE y bound)
  nx: 36                    # [-] grid points along x
  ny: 31                    # [-] grid points along y
  n_angles: 72              # [-] directions over 2 pi (even: d and -d share a value)
  velocity_fraction: 0.95   # [-] fraction of dq_max the map allows (the referee's)
  velocity_margin: 0.12     # [rad/s] kept inside that (the joint QP's dq_margin: the map holds what the QP allows)
  ik_tol: 1.0e-6            # [m] IK residual for a reachable grid point
  link_z_margin: 0.01       # [m] wrist/elbow clearance above link_z_min_base for a reachable point
