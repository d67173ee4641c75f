# The match's built-in opponent: the challenge's baseline agent (sim_bridge/baseline_opponent.py).
# Its tactics' numbers are the baseline agent's (7-dof). Positions in the playing robot's own
# base frame: table centre at x = 1.51, its goal line at x = 0.536, our goal at x = 2.484.
home_xy: [0.65, 0.0]        # [m] ready position of the universal joint (x_home)
goal_xy: [2.49, 0.0]        # [m] where a smash aims
hit_range: [0.8, 1.3]       # [m] puck x where a static puck is smashed
defend_range: [0.8, 1.0]    # [m] puck x where an approaching puck is met (stop line at the first)
defend_width: 0.45          # [m] largest |y| of a puck it defends
max_hit_velocity: 1.2       # [m/s] mallet speed of a smash
defend_velocity: 0.05       # [m/s] sideways mallet speed at a defence
prepare_velocity: 0.2       # [m/s] mallet speed pushing a stuck puck out
default_linear_vel: 0.6     # [m/s] planning speed of the way home and of a prepare
min_return_time: 1.0        # [s] shortest way home
max_prediction_time: 1.0    # [s] longest puck prediction; a smash arrives this long after its decision
plan_steps: 5               # [ticks] a plan's chunk: replanned every 5 ticks (100 ms)
switch_min_steps: 15        # [ticks] a tactic holds this long before another may start
end_steps: 4                # [ticks] a failing condition this long ends a tactic
count_threshold: 3          # [ticks] a puck reading (static / approaching / across) counts after more than this
static_speed: 0.15          # [m/s] slower than this: static
transversal_cos: 0.15       # [-] |cos| of the heading to x below this: moving across
observation_std: 0.0005     # [m] noise on the puck position it sees (as the mocap's)
tracker_accel_std: 2.0      # [m/s^2] its Kalman filter's process noise (white acceleration)
tracker_reset_jump: 0.1     # [m] an observation this far from the estimate restarts the filter
max_ee_speed: 1.6           # [m/s] a plan faster than this gets more time
max_ee_acc: 12.0            # [m/s^2] a plan with more acceleration gets more time; braking after a plan
ee_x_margin: 0.02           # [m] margin kept inside the EE x lower bound
ee_y_margin: 0.02           # [m] margin kept inside the EE |y| bound
position_gain: 12.0         # [1/s] mallet position feedback of the IK
posture_gain: 2.0           # [1/s] null-space pull toward the home posture
height_gain: 20.0           # [1/s] feedback holding the universal joint height
joint_margin: 0.03          # [-] extra fraction kept inside the 0.95 joint position limits
joint_speed_fraction: 0.75  # [-] fraction of the joint velocity limits the IK may command
seed: 0                     # seed of the observation noise
