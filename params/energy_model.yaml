# Provenance of energy_model.pt (shooting energy model, airli_ros.core.energy_model).
# Reproduce: python -m airli_ros.core.shooting train --data runs/shooting_dataset.npz --seed 0 --out params/energy_model.pt --no-progress
command: python -m airli_ros.core.shooting train --data runs/shooting_dataset.npz
  --seed 0 --out params/energy_model.pt --no-progress
seed: 0
dataset_size: 2000
dataset_seed: 0
dataset_seconds: 386.6
train_seconds: 119.1
puck_model: learned
speed_source: map
final_train_loss: 3.1965
final_val_loss: 3.3145
final_val_median_abs_err_deg: 1.034
energy_model:
  hidden:
  - 64
  - 64
  - 64
  quality_hidden:
  - 64
  - 64
  angle_harmonics: 1
  negatives: 256
  epochs: 60
  batch_size: 128
  lr: 0.002
  weight_decay: 1.0e-05
  val_fraction: 0.1
  mirror: true
  eval_grid: 721
angle_range:
- -1.2
- 1.2
