# The node set that `airli up` starts (airli_ros/jobs/up.py), its two profiles and the
# defaults of `airli topics` (airli_ros/jobs/topics.py).
#
# Each node runs as its own process: python -m MODULE ARGS --ros-args -r __ns:=NS
# -p use_sim_time:=BOOL -p KEY:=VALUE ... (or, with `airli up --compose`, all nodes in
# one process on one EventsExecutor; the node's main() must start it through
# airli_ros.nodes.common.run_node, and `name` must be the name the node gives itself).
# A node is listed in a profile when it has an entry under `profiles`; `args` are its
# command-line options, `params` ROS parameters (a node ignores parameters it does not
# declare). Placeholders filled in by the launcher: {topics_file} {robot} {clock_mode}
# {task} {seed} {limits_file} {start_paused}.
# Convention for the graph's nodes: declare the ROS parameters `topics_file` and `robot`
# (the sim/real switch is then this file, not a code change).

launcher:
  ready_timeout_s: 60.0       # [s] a node not in the ROS graph this long after its start counts as failed (cold imports of torch/pinocchio on 2 busy cores take 10-20 s)
  shutdown_timeout_s: 5.0     # [s] after SIGINT, wait this long for each node, then SIGKILL its process group
  poll_period_s: 0.1          # [s] how often processes and the ROS graph are checked
  status_period_s: 5.0        # [s] one health line from /diagnostics this often (0: never)
  diagnostics_stale_s: 3.0    # [s] a node whose last diagnostics are older than this shows as STALE
  status_listen_s: 2.5        # [s] `airli up --status`: listen to /diagnostics this long, then print
  diagnostics_grace_s: 5.0    # [s] a node in the ROS graph that publishes no diagnostics named "NODE: ..." counts as up after this
  stderr_tail_lines: 12       # [-] lines of a failed node's stderr that are printed
  restart_delay_s: 1.0        # [s] `--restart`: wait before starting a failed node again
  max_restarts: 3             # [-] `--restart`: restarts per node at most

topics_tool:
  discovery_s: 1.0            # [s] `airli topics list`: wait for discovery this long before listing
  wait_s: 5.0                 # [s] echo / hz / call: wait this long for the topic's publisher or the service
  hz_window_s: 1.0            # [s] `airli topics hz`: one line of figures per window
  qos_depth: 100              # [-] subscription queue depth of echo / hz

profiles:
  sim:
    description: MuJoCo sim bridge + our node set, sim time from the bridge's /clock
    topics_file: topics_sim
    robot: iiwa_1
    bridge: true              # the sim bridge is the time source (/clock): others run with use_sim_time
    use_sim_time: true
    discovery_range: LOCALHOST  # ROS_AUTOMATIC_DISCOVERY_RANGE for every process: nothing leaves this machine
    domain_id: -1             # ROS_DOMAIN_ID; -1: keep the one in the environment
    clock_mode: realtime      # realtime | lockstep | fast (bridge)
    task: match               # hit | defend | prepare | match (bridge's first episode)
    seed: 0
    requires_confirmation: false
    start_paused: false
    paused_node: ""
    required_services: []
    record_profiles: [inputs, internal, commands, diagnostics]  # params/bags.yaml profiles for --record
  real:
    description: the real table (robot driver + OptiTrack), no bridge; wall time
    topics_file: topics_real
    robot: iiwa_1
    bridge: false
    use_sim_time: false
    # The robot driver and the tracker run on other hosts: discovery must reach the subnet.
    # Run every host of the table on one ROS_DOMAIN_ID (export it before `airli up --real`;
    # the launcher prints the one it uses) and keep the table's network separate.
    discovery_range: SUBNET
    domain_id: -1
    clock_mode: realtime      # unused (no bridge)
    task: match               # unused (no bridge)
    seed: 0                   # unused (no bridge)
    requires_confirmation: true   # --limits FILE (validated as RobotParams) and --i-understand-this-moves-the-robot
    start_paused: true        # joint_qp starts holding the arm (start_paused:=true) and plays on its ~/start call
    paused_node: joint_qp
    required_services: [start, stop]  # Trigger services paused_node must offer (~/start, ~/stop), else the set is stopped
    record_profiles: [inputs, internal, commands, diagnostics]

nodes:
  sim_bridge:
    module: sim_bridge.bridge_node
    namespace: ""
    clock_source: true        # publishes /clock; never runs with use_sim_time
    profiles:
      sim:
        args: [--clock-mode, "{clock_mode}", --task, "{task}", --seed, "{seed}", --topics, "{topics_file}"]
        # Joint states and /clock at 250 Hz, not the real robot's 1 kHz: each 1 kHz stream
        # costs every subscriber about 10 % of a core in rclpy (0.1 ms a message), and with
        # four joint-state readers and five clock readers a 2-core machine is saturated
        # (late bridge ticks, late commands, limits broken). See NOTES.md.
        # A match's far robot is the challenge's baseline agent, driven inside the bridge
        # (match_opponent: external leaves iiwa_2 to a second node set, e.g. self-play).
        params: {joint_state_rate_hz: 250.0, clock_rate_hz: 250.0, match_opponent: baseline}
  puck_estimator:
    module: airli_ros.nodes.puck_estimator
    namespace: "/{robot}"
    profiles:
      # clock_mode (the bridge's): with lockstep the nodes tick on each /clock sample
      # (airli_ros/nodes/common.py: create_control_timer); the real profile runs on wall time
      sim: &sim_params
        params: {topics_file: "{topics_file}", robot: "{robot}", clock_mode: "{clock_mode}"}
      real: &robot_params
        params: {topics_file: "{topics_file}", robot: "{robot}"}
  mode_selector:
    module: airli_ros.nodes.mode_selector
    namespace: "/{robot}"
    profiles:
      sim: *sim_params
      real: *robot_params
  contact_planner:
    module: airli_ros.nodes.contact_planner
    namespace: "/{robot}"
    profiles:
      sim: *sim_params
      real: *robot_params
  mallet_mpc:
    module: airli_ros.nodes.mallet_mpc
    namespace: "/{robot}"
    profiles:
      sim: *sim_params
      real: *robot_params
  joint_qp:
    module: airli_ros.nodes.joint_qp
    namespace: "/{robot}"
    profiles:
      sim:
        params: {topics_file: "{topics_file}", robot: "{robot}", start_paused: "{start_paused}",
                 clock_mode: "{clock_mode}"}
      real:
        params: {topics_file: "{topics_file}", robot: "{robot}", start_paused: "{start_paused}",
                 robot_limits_file: "{limits_file}"}
