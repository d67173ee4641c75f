# The joint QP node (airli_ros/nodes/joint_qp.py): the only node that publishes the arm's
# joint command. QP weights, limits margins and the reference watchdog live in
# control.yaml (section joint_qp: watchdog_timeout 0.1 s = "no fresh reference for
# 100 ms -> brake") and are also ROS parameters under "joint_qp." (-p
# joint_qp.watchdog_timeout:=0.1). Every key here is a ROS parameter too (-p name:=value).
# Run with use_sim_time:=true against the sim bridge.
#
# Start state. start_paused: false here (the sim profile). The real profile (`airli up
# --real`, params/graph.yaml) passes start_paused:=true and robot_limits_file:=FILE: the
# node then comes up PAUSED and holds the arm where it is (braking to rest, q held) whatever
# the MPC sends, and offers ~/start, ~/pause, ~/stop (std_srvs/Trigger). On ~/start it
# first APPROACHES: the same QP with the joint speed limits scaled by
# approach_speed_fraction, so the arm moves to the MPC's reference (home, from the HOME
# mode) and into the QP's working posture slowly; once it rests there (mallet within
# approach_pos_tol_m of a resting reference, joints slower than hold_speed_tol_rad_s) it
# plays at full speed (0.95 of the limits minus the QP margins). While the MPC plans
# strikes (never at rest) the arm stays slow. ~/stop brakes at once (a command
# inside the service call) and holds until ~/start (which approaches again); ~/pause
# brakes from the next tick. Any start after a pause or stop approaches the same way, in
# the sim too.
rate_hz: 50.0                   # [Hz] joint command rate on the node's ROS clock; may be higher (the reference is extrapolated); lockstep sim advances 20 ms per command, so use 50 there
topics_file: topics_sim         # topics file (params/topics_sim.yaml or topics_real.yaml), one section per robot
robot: iiwa_1                   # section of the topics file: the robot this node commands
control_file: control           # params/control.yaml, section joint_qp
table_file: table               # params/table.yaml (reachable region of references)
robot_limits_file: ""           # robot facts and limits (keys of params/robot.yaml); "" = params/robot.yaml; the real profile passes --limits FILE
start_paused: false             # true: come up PAUSED, holding the arm until ~/start (real profile: true)
approach_speed_fraction: 0.25   # [-] joint speed limits are scaled by this after ~/start until the reference is reached (1.0: no approach phase)
approach_pos_tol_m: 0.01        # [m] the approach ends when the mallet is this close to a resting reference ...
approach_rest_speed_mps: 0.02   # [m/s] ... the reference is slower than this (the MPC's go-to home is done) and every commanded joint speed is below hold_speed_tol_rad_s (posture reached)
continuation: true              # a second trajectory point 40 ms ahead: the command continued one period at its own acceleration (velocity clipped to the limits), which the robot's controller follows when the next command comes late (without it the arm runs out to rest, or a JTC holds the last point)
resync_tol_rad: 0.2             # [rad] a measured joint position this far from the last command (max over joints; tracking lags by hundredths) is a teleport (sim reset, the sim's homing): the controller restarts from the measurement
hold_speed_tol_rad_s: 0.05      # [rad/s] braking (pause, stop, watchdog, bad input): once every commanded joint speed is below this, the node holds that position with dq = 0 (no null-space creep)
joint_state_timeout_s: 0.05     # [s] a joint state older than this (stamp vs ROS time) is stale: the last command is decelerated
joint_state_max_future_s: 0.05  # [s] a joint state stamped further ahead of the clock is unusable (same fallback)
joint_state_reject_future_s: 0.5 # [s] a joint state stamped this far ahead is dropped on arrival (it must not block the ordering)
joint_state_max_jump_rad: 0.05   # [rad] a joint state this far (any joint) from the previous one carried forward is a jump ...
joint_state_jump_confirm: 5      # [-] ... taken only once this many states in a row agree with it (a real move, e.g. a sim reset)
reference_max_future_s: 0.1     # [s] a reference stamped further ahead of the clock is rejected (braking until a good one)
reference_period_s: 0.02        # [s] the MPC's tick period (mallet_mpc_node.yaml rate_hz 50)
reference_sync_s: 0.01          # [s] ROS time a tick waits for the reference of its own MPC tick (lockstep: MPC then QP in one tick); 0: never wait
reference_sync_wall_s: 0.1      # [s] wall time a tick waits for it at most (lockstep with a slow MPC; a silent MPC is never waited for)
reference_bounds_tol_m: 0.05    # [m] references farther than this outside the reachable region (EE x >= ee_x_min, |y| <= ee_y_abs_max, x <= centre line; widened to include the mallet's measured position, where a plan may start) are rejected
reference_max_distance_m: 0.25  # [m] a reference farther than this from the measured mallet was planned for another arm state (before a teleport) or is garbage: brake that tick (the MPC's next state is within one step, <= 0.12 m at 5 m/s)
reference_max_speed_mps: 6.0    # [m/s] faster references are rejected (the MPC plans <= 5 m/s)
reference_max_acc_mps2: 1000.0  # [m/s^2] references accelerating more are rejected as garbage (the MPC plans <= 20 m/s^2, its braking candidate more at a bound)
accept_empty_frame: true        # a reference with an empty header.frame_id counts as in the base frame
stats_window: 2000              # [-] ticks in the solve-time figures of /diagnostics
diagnostics_period_s: 1.0       # [s] /diagnostics period (steady time, so also while sim time is paused)
log_period_s: 2.0               # [s] at most one warning per reason in this period
