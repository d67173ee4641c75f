# Shooting dataset metadata (airli_ros.core.shooting.generate_dataset).
# Reproduce: python -m airli_ros.core.shooting generate --n 2000 --seed 0 --workers 2 --out runs/shooting_dataset.npz --meta-out params/shooting_dataset_meta.yaml --no-progress
n: 2000
seed: 0
workers: 2
seconds: 386.6
puck_model: learned
speed_source: map
cost:
  w_p: 1.0
  w_v: 0.2
  w_pen: 0.5
  p_min: 0.5
  infeasible_cost: 0.5
  angle_min: -1.2
  angle_max: 1.2
  grid_size: 69
  refine_size: 17
  mc_samples: 32
  mc_seed: 7
  horizon: 3.0
  sample_dt: 0.08
  chunk_steps: 3
  stop_speed: 0.05
  goal_softness: 0.01
  rollout_max_substep: 0.08
  mallet_margin: 0.0
  exec_angle_sigma: 0.05
  exec_angle_sigma_x:
  - 0.75
  - 0.83
  - 0.88
  - 1.1
  - 1.16
  - 1.26
  exec_angle_sigma_by_x:
  - 0.14
  - 0.05
  - 0.016
  - 0.016
  - 0.03
  - 0.08
  exec_speed_scale: 0.96
  exec_speed_sigma: 0.08
dataset:
  x_min: 0.7
  x_max: 1.4
  y_abs_max: 0.42
  speed_max: 0.8
  states_per_task: 8
command: python -m airli_ros.core.shooting generate --n 2000 --seed 0 --workers 2
  --out runs/shooting_dataset.npz --meta-out params/shooting_dataset_meta.yaml --no-progress
p_star_mean: 0.8094
cost_star_mean: -1.0059
