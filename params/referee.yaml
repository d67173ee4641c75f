# The referee of the sim bridge (sim_bridge/referee.py), the task start
# distributions (sim_bridge/tasks.py) and the hit task's figure-eight opponent
# (sim_bridge/opponent_pattern.py). Numbers are the air-hockey challenge's rules
# unless a comment says otherwise. Table frame: x toward the opponent (iiwa_2).
# Constraint values (EE box, wrist/elbow height, 0.95 joint limits) come from robot.yaml.

referee:
  agent_dt: 0.02            # [s] one agent step; the referee runs once per step
  chunk_steps: 500          # [steps] penalty chunk; each penalty type counts at most once per chunk
  episode_steps: 500        # [steps] hit / defend / prepare episode length (10 s)
  match_steps: 45000        # [steps] match length (15 min)
  fault_time: 15.0          # [s] puck kept on one side longer than this is a fault
  side_x_min: 0.15          # [m] |x| from which a puck counts as "on a side" (fault) and below which it is "in the middle"
  faults_per_point: 3       # [-] every this many faults give the opponent a point
  middle_vx_max: 0.025      # [m/s] |vx| below which a puck in the middle is stuck
  middle_time: 0.0          # [s] stuck this long in the middle -> puck reset (challenge: at once)
  winner_penalty_max: 135.0 # [points] a winner's penalty sum may not exceed this (1.5 per chunk x 90)
  ee_position_points: 3.0   # [points] EE outside its box (x, |y|, z band), base frame
  wrist_elbow_points: 3.0   # [points] wrist (link 7) or elbow (link 4) below link_z_min_base
  joint_position_points: 2.0  # [points] |q| > limit_fraction q_max
  joint_velocity_points: 1.0  # [points] |dq| > limit_fraction dq_max
  compute_major_max: 0.2    # [s] max agent compute time above this -> major
  compute_mean_max: 0.02    # [s] mean agent compute time above this -> major
  compute_middle_max: 0.1   # [s] max above this -> middle
  compute_minor_max: 0.02   # [s] max above this -> minor (also: a step counted as a compute-time violation)
  compute_major_points: 2.0   # [points]
  compute_middle_points: 1.0  # [points]
  compute_minor_points: 0.5   # [points]
  restart_x_abs: 0.5        # [m] |x| of the rest point where the puck restarts after goal / fault / reset (project choice)
  restart_y: 0.0            # [m] y of that point (project choice)
  restart_tolerance: 0.05   # [m] puck rules resume once the puck is this close to the restart point...
  restart_timeout: 1.0      # [s] ...or this long after the restart event (project choice)
  success_x_min: -0.8       # [m] defend / prepare success: x > this ...
  success_x_max: -0.2       # [m] ... and x <= this
  success_vx_max: 0.1       # [m/s] ... and vx < this
  prepare_y_abs_max: 0.39105  # [m] prepare success also needs |y| < this
  early_end: true           # end episodes early as the challenge does (see Referee docstring)
  defend_stop_speed: 0.1    # [m/s] defend episode ends once the puck is slower than this

tasks:
  hit_x_range: [-0.7, -0.2]       # [m] puck start x
  hit_y_abs_max: 0.39125          # [m] puck start |y| (rim - puck radius - 2 mallet radii)
  hit_speed_range: [0.0, 0.5]     # [m/s] puck start speed
  hit_heading_half_range: 1.6708  # [rad] heading within this of -x (pi/2 + 0.1)
  hit_spin_abs_max: 2.0           # [rad/s] puck start yaw rate
  defend_x_range: [0.29, 0.65]    # [m] puck start x (opponent half)
  defend_y_abs_max: 0.4           # [m] puck start |y|
  defend_speed_range: [1.0, 3.0]  # [m/s]
  defend_heading_half_range: 0.5  # [rad] heading within this of -x (toward our goal)
  defend_spin_abs_max: 10.0       # [rad/s]
  prepare_side_x_range: [-0.8, -0.2]        # [m] side strip along the |y| = 0.519 rim
  prepare_side_y_abs_range: [0.39125, 0.48535]  # [m] |y| of the side strip
  prepare_bottom_x_range: [-0.94, -0.8]     # [m] bottom strip in front of our end rim
  prepare_bottom_y_abs_range: [0.125, 0.48535]  # [m] |y| of the bottom strip (beside the goal mouth)
  match_x_abs_range: [0.2, 0.7]   # [m] |x| of the match start, on a random side
  match_y_abs_max: 0.39125        # [m]
  hit_opponent: figure8
  defend_opponent: home
  prepare_opponent: home
  match_opponent: external
  parked_ee_base: [0.62, 0.42]    # [m] opponent "parked" (an empty goal): the far robot's EE, own base frame

figure8:
  centre_base: [0.8, 0.0]   # [m] crossing point of the figure eight, far robot's base frame
  amplitude_x: 0.1          # [m] half extent along x (toward the table centre)
  amplitude_y: 0.3          # [m] half extent along y (lobes at y = +-amplitude_y)
  period: 4.0               # [s] one full figure eight
  blend_time: 1.5           # [s] smooth blend from the reset pose into the pattern
  command_lead: 0.02        # [s] commands are for t + this
  constraint_margin: 0.04   # [m] pattern stays this far inside the EE box
  ik_max_error: 0.002       # [m] IK residual above this -> hold the last command
  ik_tol: 1.0e-5            # [m] IK stops below this residual (warm start: 1-3 iterations)
  ik_iters: 20              # [-] IK iteration cap per command
  ik_posture_gain: 1.0e-3   # [-] null-space pull toward home per IK iteration (settles the joint cycle)
