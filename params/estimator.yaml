# Puck EKF (airli_ros.core.puck_ekf.EstimatorConfig). Base frame, SI units.
mocap_sigma: 0.0005          # [m] std of one mocap position coordinate (R = sigma^2 I)
gate_probability: 0.999      # [-] chi-square (2 dof) probability of the Mahalanobis gate
loss_timeout: 0.1            # [s] no valid sample for longer than this: re-initialise
init_samples: 3              # [-] samples for the velocity initialisation (finite-difference fit)
init_max_span: 0.06          # [s] initialisation samples older than this are dropped
init_consistency: 0.001      # [m] RMS residual allowed for the initialisation fit (0.002 let 3 samples straddling a
                             #     rim or mallet contact through: post-contact velocity RMSE 4.9 -> 2.0 cm/s (rim),
                             #     5.9 -> 2.4 (mallet) on held-out seed 2000; pure noise leaves about 0.3 mm)
init_probation: 1            # [-] a sample gated this soon (samples) after an initialisation restarts it from that sample
                             #     (its fit straddled a contact): held-out seed 500, rim 3.08 -> 2.12 cm/s; occlusion
                             #     recovery worst 25 -> 42 ms (the restart costs 2 samples)
teleport_samples: 3          # [-] consecutive gated, mutually consistent samples that re-initialise
teleport_consistency: 0.002  # [m] RMS residual allowed for those samples' fit
teleport_threshold: 0.05     # [m] such a re-init is a "teleport" beyond this distance from the belief, else "diverged"
max_speed: 15.0              # [m/s] initial velocities above this are rejected as inconsistent
max_future: 0.05             # [s] stamps later than t_now + this are rejected
out_of_table_margin: 0.2     # [m] positions farther than this outside the rims are rejected
duplicate_tolerance: 1.0e-6  # [s] stamps this close to the previous one are duplicates
time_reset_samples: 5        # [-] this many out-of-order stamps in a row: time went back, reset
cov_floor: 1.0e-14           # [SI^2] smallest covariance eigenvalue kept
init_vel_var_min: 1.0e-6     # [m^2/s^2] lower bound of the initial velocity variance
unknown_cov_diag: [1.0, 0.3, 9.0, 9.0]  # [m^2, m^2, m^2/s^2, m^2/s^2] covariance reported while invalid
accel_noise_density: 3.0e-9     # [m^2/s^3] white-acceleration noise added to the model's free-flight noise (tuned on seed 500)
contact_window: 0.03         # [s] after a predicted contact, an improbable sample inflates the velocity covariance
contact_velocity_sigma_max: 0.5  # [m/s] largest extra velocity std such a sample may ask for (beyond: gated)
contact_gate_probability: 0.99  # [-] after a contact, samples beyond this chi-square (2 dof) quantile inflate to it
