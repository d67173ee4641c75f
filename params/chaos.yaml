# The fault-injection harness (`airli chaos`, bench/faults.py; airli_ros/jobs/chaos.py).
# The graph of params/graph.yaml (profile sim, realtime bridge) plays a match; the
# harness sits between the bridge and our nodes on the joint-state and mocap topics
# (the bridge publishes them under `raw_prefix`, the injector relays them) and injects
# one scenario at a time. Times are sim time unless they say wall.

harness:
  raw_prefix: /chaos/raw         # the bridge's joint states and mocap go here; the injector relays them to the real names
  task: match                    # bridge task of every trial (reset with the trial's seed)
  trials: 3                      # [-] seeded trials per scenario (--trials)
  quick_trials: 1                # [-] trials per scenario with --quick
  settle_s: 2.0                  # [s] after the trial's reset: play this long before the fault (mid-rally)
  quick_settle_s: 1.2            # [s] the same with --quick
  jitter_s: 0.5                  # [s] fault start drawn uniformly in [settle, settle + jitter] (seeded)
  recover_s: 2.0                 # [s] observed after the fault ends (or after a restarted node is up)
  quick_recover_s: 1.2           # [s] the same with --quick
  kill_hold_s: 0.6               # [s] a killed node stays dead this long before its restart (the brake is watched meanwhile)
  freeze_s: 0.3                  # [s] SIGSTOP -> SIGCONT
  mocap_window_s: 1.5            # [s] dropout / noise / outlier / duplicate / reorder windows
  occlusion_s: 0.2               # [s] no puck sample at all
  mocap_dropout: 0.3             # [-] fraction of puck samples lost (dropout scenario)
  mocap_noise_factor: 5.0        # [-] total mocap noise = this x the bridge's nominal sigma
  mocap_outlier_m: 0.10          # [m] outlier offset (random direction in the table plane)
  mocap_outlier_rate: 0.1        # [-] fraction of samples turned into outliers
  latency_spike_s: 0.05          # [s] extra delay of every puck sample in the spike window
  latency_window_s: 0.5          # [s] length of the latency spike window
  joints_stale_s: 0.1            # [s] no joint state at all
  joints_half_window_s: 1.5      # [s] joint states at half rate this long
  clock_jump_s: 2.0              # [s] /clock steps back by this much (one sample, as a looping bag does)
  cpu_load_s: 3.0                # [s] two busy processes (one per core) this long
  cpu_load_procs: 2              # [-] busy processes
  fuzz_s: 2.0                    # [s] fuzzed messages published this long per topic
  fuzz_rate_hz: 100.0            # [Hz] fuzzed messages per second (on top of the real stream)
  diagnostics_wait_s: 1.5        # [s] wall: wait for the nodes' next /diagnostics before reading counters
  ready_timeout_s: 90.0          # [s] wall: the whole graph (or a restarted node) must be up within this
  call_timeout_s: 5.0            # [s] wall: bridge reset service call

measures:
  rest_speed_rad_s: 0.05         # [rad/s] the arm is at rest when every commanded joint speed is below this (joint_qp hold_speed_tol)
  fresh_window_s: 0.1            # [s] play is on when each internal stream (puck state, mode, plan, reference, command) arrived within this
  brake_within_s: 0.1            # [s] target: the watchdog's brake begins this soon after the last fresh reference
  rest_within_s: 0.4             # [s] target: commanded to rest this soon after the last fresh reference (watchdog + braking from the speed limits)
  resume_within_s: 1.0           # [s] target: play resumes this soon after a restarted node is up / a fault ends
  reacquire_within_s: 0.05       # [s] target: a valid puck state this soon after the first valid sample after a mocap loss
  lag_within_s: 0.1              # [s] target: no stream falls behind by more than this (degrade, do not queue)
  inflight_s: 0.02               # [s] a reference received this soon after a kill / SIGSTOP was sent before it
