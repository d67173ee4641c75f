# The MuJoCo sim: scene physics, the robots' low-level controller and the
# in-process sim (sim_bridge/scene.py, controller.py, sim.py). The bridge node's
# own settings (topics, clock, simulated motion capture) are in bridge_node.yaml.
# Table frame: origin at the table centre on the surface, x toward
# the opponent (iiwa_2), z up. Rule numbers live in referee.yaml, geometry in
# table.yaml, robot limits in robot.yaml.
# Physics constants were tuned with `.venv/bin/python bench/puck_physics.py`
# against the challenge table's measured behaviour (DESIGN.md section 3).

sim:
  agent_dt: 0.02              # [s] one control period: step() length, referee and built-in opponent rate (= referee.agent_dt)
  max_reach_ratio: 1.5        # [-] a point whose cubic would need a mean joint speed above this x the velocity limit is rejected ("unreachable": planned for another arm state, e.g. from joint states before a reset); the arm keeps its last valid target
  block_commands_while_homing: false  # true: a robot sent home (goal, fault) ignores commands until it is there (its controller then plans from commands that were never executed, and the first one after the move jerks the arm); false: a commanded robot's next command ends the move home

physics:
  timestep: 0.001             # [s] physics step (1 kHz)
  integrator: implicitfast    # Euler is unstable with the stiff servos
  cone: elliptic              # friction cone of the contacts
  impratio: 1.0               # [-] friction-to-normal impedance ratio
  puck_decay_rate: 0.5        # [1/s] free slide dv/dt = -rate v (slide-joint damping = rate * puck mass)
  puck_yaw_damping: 2.0e-6    # [N m s/rad] yaw hinge damping (spin decays at this / yaw inertia)
  puck_inertia_ratio: 0.65    # [-] puck yaw inertia / (m r^2); sets the tangential speed kept at a rim (~0.8)
  rim_thickness: 0.05         # [m] rim boxes, outward from the inner faces
  rim_half_height: 0.05       # [m] rims span +-this about the surface (reach below it)
  rim_solref: [-2.0e+5, -94.0]   # [1/s^2, 1/s] rim contact stiffness, damping (direct form): normal e ~0.73
  rim_solimp: [0.99, 0.99, 0.001, 0.5, 2.0]  # [-, -, m, -, -] constant impedance (speed-independent e)
  rim_friction: [1.0, 0.0, 0.0]  # [-] sliding, torsional, rolling: high enough that the puck spins up
  mallet_solref: [-2.0e+5, -260.0]  # [1/s^2, 1/s] puck-mallet contact (direct form): e ~0.4 into a held mallet
  mallet_solimp: [0.99, 0.99, 0.001, 0.5, 2.0]  # [-, -, m, -, -]
  mallet_friction: [0.1, 0.0, 0.0]  # [-] sliding, torsional, rolling: some spin transfer at glancing hits

controller:
  kp: [1500, 1500, 1200, 1200, 1000, 1000, 500]   # [N m/rad] PD position gains J1..J7
  kd: [60, 80, 60, 30, 10, 1, 0.5]                 # [N m s/rad] PD velocity gains J1..J7
  velocity_filter_gain: 0.274   # [-] observed dq = 0.274 new + 0.726 old, per 1 ms step
  min_horizon: 0.003            # [s] a command closer than this in time (it came late) is reached in this time.
                                #     A late command's cubic starts where the command was meant to start (its
                                #     stamp) and the arm follows the previous command's continuation until it
                                #     comes, so it is only a small correction (lockstep commands span 0.02 s)
  home_speed_fraction: 0.5      # [-] peak joint speed of a move home, fraction of the velocity limit
  home_min_duration: 0.5        # [s] shortest move home
  run_out_decel: [8.0, 8.0, 10.0, 10.0, 12.0, 15.0, 15.0]  # [rad/s^2] a segment that ends with no next command
                                #     (it came late) runs out to rest at this deceleration, then holds

