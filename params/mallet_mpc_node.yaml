# The mallet MPC node (airli_ros/nodes/mallet_mpc.py): how the VP-STO MPC is run and
# published. MPC parameters live in control.yaml (section mpc) and are also ROS
# parameters under "mpc." (-p mpc.n_candidates:=400); rest points in agent.yaml. Every
# key here is a ROS parameter too (-p name:=value). Run with use_sim_time:=true against
# the sim bridge.
rate_hz: 50.0                  # [Hz] tick rate on the node's ROS clock (sim time under use_sim_time)
topics_file: topics_sim        # topics file (params/topics_sim.yaml or topics_real.yaml), one section per robot
robot: iiwa_1                  # section of the topics file: the robot this node plays for
control_file: control          # params/control.yaml, section mpc
agent_file: agent              # params/agent.yaml: home_xy, defend_rest_xy (the in-process agent's)
table_file: table              # params/table.yaml
robot_limits_file: ""          # robot facts and limits; "" = params/robot.yaml
seed: 0                        # [-] seed of the candidate sampler (same seed + same inputs = same references)
joint_state_timeout_s: 0.05    # [s] a joint state older than this (stamp vs ROS time) is stale: braking reference
joint_state_max_future_s: 0.05 # [s] a joint state stamped further ahead of the clock: braking reference
plan_max_age_s: 0.2            # [s] a contact plan older than this is ignored: go to the rest point
plan_max_future_s: 0.1         # [s] a contact plan stamped further ahead of the clock is rejected
plan_period_s: 0.02            # [s] the contact planner's tick period (contact_planner_node.yaml rate_hz 50)
plan_sync_s: 0.01              # [s] ROS time a tick waits for its period's plan while the planner is alive (lockstep: planner then MPC in one tick; realtime: the tick falls in behind the planner's); 0: never wait
plan_sync_wall_s: 0.1          # [s] wall time a tick waits for it at most
accept_empty_frame: true       # a contact plan with an empty header.frame_id counts as in the base frame
compute_budget_s: 0.02         # [s] wall time per tick; slower ticks are counted and logged (slow_ticks)
stats_window: 500              # [-] ticks in the compute-time figures of /diagnostics
diagnostics_period_s: 1.0      # [s] /diagnostics period (steady time, so also while sim time is paused)
log_period_s: 2.0              # [s] at most one warning per reason in this period
