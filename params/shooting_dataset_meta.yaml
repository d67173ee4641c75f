# Shooting dataset metadata (airli_ros.core.shooting.generate_dataset).
# Reproduce: python -m airli_ros.core.shooting generate --n 2000 --seed 0 --workers 2 --out runs/shooting_dataset.npz --meta-out params/shooting_dataset_meta.yaml --no-progress
n: 2000
seed: 0
workers: 2
seconds: 259.3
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
  exec_angle_sigma: 0.06
  exec_speed_scale: 0.86
  exec_speed_sigma: 0.12
dataset:
  x_min: 0.7
  x_max: 1.4
  y_abs_max: 0.42
  speed_max: 0.8
  states_per_task: 8
command: python -m airli_ros.core.shooting generate --n 2000 --seed 0 --workers 2
  --out runs/shooting_dataset.npz --meta-out params/shooting_dataset_meta.yaml --no-progress
p_star_mean: 0.7284
cost_star_mean: -0.9189
