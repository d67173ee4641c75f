# The sim bridge node (sim_bridge/bridge_node.py): how the MuJoCo sim is published.
# Sim physics and control live in bridge.yaml (sim_params_file), topic names in
# topics_sim.yaml (topics_file). Every key is also a ROS parameter (-p name:=value).
# All stamps are sim time (published on /clock): run the other nodes with use_sim_time.
clock_mode: realtime         # realtime | lockstep | fast
task: match                  # first episode: hit | defend | prepare | match
seed: 0                      # first episode's seed
match_opponent: task         # who plays iiwa_2 in a match: task (referee.yaml: external) | external | baseline (the challenge's baseline agent, driven by the sim) | home
autostart: true              # play after start-up and after each reset (else wait for ~/start)
topics_file: topics_sim      # params/topics_sim.yaml, sections iiwa_1 and iiwa_2
sim_params_file: bridge      # params/bridge.yaml
time_origin_s: 1.0           # [s] ROS time of the first episode's start (0 reads as "no clock yet")

joint_state_rate_hz: 1000.0  # [Hz] sensor_msgs/JointState of both robots (sim time)
joint_state_latency_s: 0.0   # [s] publish time minus stamp

mocap_rate_hz: 120.0         # [Hz] puck / opponent-mallet samples (the organisers' OptiTrack)
mocap_output: both           # pose (PoseStamped) | tf (TFMessage TableHome -> Puck) | both
mocap_noise_pos_m: 0.0005    # [m] Gaussian sigma per axis (real tracker: 0.5 mm)
mocap_noise_yaw_rad: 0.005   # [rad] Gaussian sigma of the yaw
mocap_latency_s: 0.005       # [s] a sample stamped t is published at t + this
mocap_dropout: 0.0           # [-] probability that a sample is lost (puck and mallet drawn apart)
mocap_opponent_mallet: true  # also publish the opponent's mallet

clock_rate_hz: 1000.0        # [Hz] /clock in sim time (realtime, fast); lockstep: once per period
status_rate_hz: 10.0         # [Hz] airli_msgs/GameStatus (steady time), plus one per referee event
diagnostics_period_s: 1.0    # [s] /diagnostics period (steady time)

command_max_age_s: 0.1       # [s] a command stamped longer ago than this is stale (stamp 0: unchecked)
command_max_lead_s: 0.1      # [s] a command stamped further ahead than this is rejected ("future")
command_max_horizon_s: 0.5   # [s] largest time_from_start accepted (0 means one control period)
late_tick_tolerance_s: 0.001 # [s] realtime: a physics step done later than this after its slot is late
max_catchup_steps: 5         # [-] realtime: physics steps per timer tick at most (older backlog is skipped)
lockstep_resend_s: 1.0       # [s] lockstep: no step for this long (wall time) -> re-send joint states and /clock (late-started nodes); 0: never
log_period_s: 2.0            # [s] at most one log line per rejection reason in this period
