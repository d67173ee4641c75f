# The mode selector node (airli_ros/nodes/mode_selector.py): how the behaviour state
# machine is run and published. Its thresholds live in modes.yaml (modes_file) and are
# also ROS parameters under "modes." (-p modes.min_dwell:=0.2). Every key here is a ROS
# parameter too (-p name:=value). Run with use_sim_time:=true against the sim bridge.
rate_hz: 50.0               # [Hz] airli_msgs/Mode publishing rate, on the node's ROS clock (sim time under use_sim_time)
topics_file: topics_sim     # topics file (params/topics_sim.yaml or topics_real.yaml), one section per robot
robot: iiwa_1               # section of the topics file: the robot this node set plays for
modes_file: modes           # state machine thresholds (params/modes.yaml)
table_file: table           # table geometry (params/table.yaml)
max_future_s: 0.05          # [s] a puck state stamped further ahead of the node clock is rejected (clock jump, bad stamp)
accept_empty_frame: true    # accept a puck state with an empty header.frame_id as being in the base frame
diagnostics_period_s: 1.0   # [s] /diagnostics period (steady time, so also while sim time is paused)
log_period_s: 2.0           # [s] at most one warning per bad-input reason in this period
task: match                 # task hint (hit | defend | prepare | match): in defend/prepare a SHOOT decision is published as HOME unless agent.yaml's shoot_in_defend/shoot_in_prepare; settable at run time
agent_file: agent           # pipeline choices shared with the in-process agent (params/agent.yaml: shoot_in_defend, shoot_in_prepare)
