# contact_planner node (airli_ros/nodes/contact_planner.py): ROS-side settings.
# The planners' own parameters are params/contact.yaml and params/shooting.yaml.
rate_hz: 50.0            # [Hz] planning rate on ROS time
task: match              # task hint, read at start: in agent.yaml opponent_ignored_in tasks shots ignore the opponent
topics_file: topics_sim  # topics file (one section per robot)
robot: iiwa_1            # section of the topics file this node plays for
joint_state_timeout_s: 0.1  # [s] joint states older than this: no plan (mallet state unknown)
max_future_s: 0.05       # [s] puck states, joint states and opponent poses stamped further ahead of the clock are rejected
overrun_factor: 0.8      # [-] a tick longer than this fraction of the period is logged and counted
diagnostics_period_s: 1.0  # [s]
log_period_s: 2.0        # [s] one warning per bad-input reason per period
