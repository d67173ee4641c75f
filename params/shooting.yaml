# Stochastic optimal shooting (airli_ros/core/shooting.py) and its energy model
# (airli_ros/core/energy_model.py). Base frame: table centre at x = 1.51 m, our goal
# line at x = 0.536 m, the opponent's at x = 2.484 m, goal mouth |y| <= 0.125 m.

cost:
  w_p: 1.0                # [-] weight of P(goal)
  w_v: 0.2                # [s/m] weight of E[vx at the goal line] (misses count as 0)
  w_pen: 0.5              # [-] penalty added when P(goal) < p_min
  p_min: 0.5              # [-]
  infeasible_cost: 0.5    # [-] extra cost of an angle the mallet cannot take (outside the EE box)
  angle_min: -1.2         # [rad] contact angle domain (mallet moves along (cos a, sin a))
  angle_max: 1.2          # [rad]
  grid_size: 69           # [-] coarse grid over [angle_min, angle_max] (2.0 deg steps)
  refine_size: 17         # [-] local grid over +- one coarse step around the coarse best (0.25 deg)
  mc_samples: 32          # [-] Monte-Carlo rollouts per angle
  mc_seed: 7              # [-] noise seed of every solve (common random numbers across angles and states)
  horizon: 3.0            # [s] longest rollout after the contact
  sample_dt: 0.08         # [s] rollout sample step (the crossing is interpolated on the straight slide)
  chunk_steps: 3          # [-] steps between drops of finished samples
  stop_speed: 0.05        # [m/s] a sample slower than this has missed
  goal_softness: 0.01     # [m] 0: a sample scores when the model carries it past the goal line; > 0:
                          #     smooth score Phi((mouth - |y|) / this) at the end-rim line (mouth = goal
                          #     half width - the model's mouth clearance); smooths J(a) for the distillation
  rollout_max_substep: 0.08  # [s] sub-step of the offline solver's own puck model (exact flow; saves time)
  mallet_margin: 0.0      # [m] kept inside the EE box at the contact
  # Execution noise: what our stack realises around a planned contact, measured in the sim
  # by bench/contact_sim.py --opponent parked (500 shots into an empty goal): realised /
  # planned mallet speed 0.96 median (p10 0.82, p90 0.99); post-contact direction off by
  # 0.5-0.6 deg median (1.2-1.3 p90) for contacts at table x in [-0.7, -0.4), 0.8 / 2.8
  # in [-0.4, -0.3), 3.1 / 8.9 in [-0.3, -0.2) (the arm near its reach) and 5.3 deg median
  # deeper than -0.7 (base x < 0.81, the arm near its retracted bound). Each Monte-Carlo
  # draw realises its own angle (std by the puck's base x, knots below) and speed;
  # 0 / 1 / 0 is a perfect executor.
  exec_angle_sigma: 0.05  # [rad] std of the realised contact angle (when the knot table is empty)
  exec_angle_sigma_x: [0.75, 0.83, 0.88, 1.10, 1.16, 1.26]  # [m] puck base x knots ...
  exec_angle_sigma_by_x: [0.14, 0.05, 0.016, 0.016, 0.03, 0.08]  # [rad] ... and the std there
  exec_speed_scale: 0.96  # [-] mean realised / planned mallet speed
  exec_speed_sigma: 0.08  # [-] relative std of that ratio

dataset:
  x_min: 0.70             # [m] puck x at the contact (hit region)
  x_max: 1.40             # [m]
  y_abs_max: 0.42         # [m] puck |y| at the contact
  speed_max: 0.8          # [m/s] puck speed at the contact, uniform in [0, this], any heading
  states_per_task: 8      # [-] states per worker task

speed_source: map         # map (params/speed_map.npz, airli_ros.core.speed_map) | analytic (AnalyticSpeedBound below)
puck_model: learned       # physics (params/puck_physics.yaml) | learned (params/puck_dynamics.yaml)

speed_bound:              # analytic stand-in for the speed map
  max_speed: 2.0          # [m/s] mallet speed well inside the reach
  reach_soft: 1.20        # [m] distance from the base where the outward speed starts to drop
  reach_max: 1.48         # [m] distance where the outward speed reaches 0
  x_min: 0.58415          # [m] no speed below this x (EE bound)

energy_model:
  hidden: [64, 64, 64]    # [-] energy MLP widths (input: state (4), cos/sin of the angle)
  quality_hidden: [64, 64] # [-] quality head widths (input: state; outputs: P(goal) logit, E[vx] at a*)
  angle_harmonics: 1      # [-] angle features cos(k a), sin(k a), k = 1..K
  negatives: 256          # [-] uniform negative angles per positive (InfoNCE)
  epochs: 60              # [-]
  batch_size: 128         # [-] states per step
  lr: 0.002               # [-] Adam learning rate, cosine decay to 0
  weight_decay: 1.0e-5    # [-]
  val_fraction: 0.1       # [-] states held out for the learning curve
  mirror: true            # augment with the y-mirrored state (angle -a*)
  eval_grid: 721          # [-] dense angles for the validation arg-min

sampler:
  n_samples: 64           # [-] angles per round
  rounds: 3               # [-] resample + noise rounds
  noise_init: 0.08        # [rad] noise std of the first round (halved each round)
  noise_decay: 0.5        # [-]
  temperature: 1.0        # [-] resampling weights softmax(-E / T)
  warm_samples: 4         # [-] initial angles placed around the last tick's angle
  warm_noise: 0.02        # [rad] spread of those
sampler_seed: 0           # [-]
