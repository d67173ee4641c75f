# The rule-based goalkeeper (sim_bridge/opponent.py: GoalieOpponent): `airli play
# --opponent goalie`, and the defender of `airli puck collect`'s strike episodes. Positions in the playing robot's own base frame (table centre at x = 1.51).
home_xy: [0.65, 0.0]        # [m] ready position of the universal joint
smash_speed: 1.2            # [m/s] mallet speed through the puck when smashing
max_ee_speed: 1.6           # [m/s] mallet speed limit of the planner
max_ee_acc: 12.0            # [m/s^2] mallet acceleration limit of the planner
position_gain: 12.0         # [1/s] mallet position feedback
slow_puck_speed: 0.5        # [m/s] a puck slower than this in reach is smashed
reach_x: [0.70, 1.30]       # [m] puck x range the opponent smashes in
reach_y_abs: 0.40           # [m] puck |y| range the opponent smashes in
windup: 0.12                # [m] distance behind the puck where the smash starts
follow_through: 0.10        # [m] distance past the contact point the smash aims at
defend_x: 0.72              # [m] line the defender slides along
defend_vx: -0.2             # [m/s] puck x velocity below this (toward own goal) -> defend
stuck_time: 3.0             # [s] a slow puck out of reach this long gets nudged
nudge_speed: 0.5            # [m/s] speed of the nudge
ee_x_margin: 0.02           # [m] margin kept inside the EE x lower bound
ee_y_margin: 0.02           # [m] margin kept inside the EE |y| bound
joint_margin: 0.03          # [-] extra fraction kept inside the 0.95 joint position limits
joint_speed_fraction: 0.75  # [-] fraction of the joint velocity limits the planner may command
posture_gain: 2.0           # [1/s] null-space pull toward the home posture
height_gain: 20.0           # [1/s] feedback holding the universal joint height
