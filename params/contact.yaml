# Contact planners (airli_ros/core/contact.py): shoot contact time, defend and prepare
# candidates and scores. Base frame: table centre at x = 1.51 m, our goal line at
# x = 0.536 m; the mallet stays in x >= 0.58415, |y| <= 0.47085 (EE bounds).

common:
  stale_timeout: 0.1        # [s] a belief older than this gives no plan
  max_position_std: 0.05    # [m] a belief position std above this gives no plan
  path_dt: 0.02             # [s] puck path prediction step of the shot planner (mean of the belief)
  reach_speed: 1.5          # [m/s] mean mallet speed assumed for "reachable in time"
  reach_slack: 0.02         # [m] distance the mallet covers at once
  commit_min: 0.04          # [s] the previous contact time is kept while at least this far ahead
  mallet_margin: 0.01       # [m] kept inside the mallet box (rims minus radius, EE bounds); at least the
                            #     mallet MPC's bound_margin (control.yaml), which refuses a contact outside its own box
  lock_time: 0.12           # [s] a valid plan whose contact is closer than this is held unchanged ...
  lock_tolerance: 0.02      # [m] ... while the puck still arrives within this of the planned point ...
  follow_through: 0.04      # [s] ... and for this long after the contact time

shoot:
  t_min: 0.4                # [s] earliest contact, from now (time for the run-up: 0.25 gave 19/30 hit
                            #     successes, 0.4 24/30, 0.5 22/30 on seeds 1000-1029)
  t_max: 1.0                # [s] latest contact, from now
  x_min: 0.70               # [m] hit region (puck centre) ...
  x_max: 1.40               # [m]
  y_abs_max: 0.42           # [m]
  speed_max: 0.8            # [m/s] a faster puck is not shot
  speed_fraction: 1.0       # [-] mallet speed at the contact, fraction of the speed map's
  reach_accel: 12.0         # [m/s^2] > 0: the contact state (position and velocity) must be reachable
                            #     time-optimally at this acceleration from the mallet's state ...
  reach_time_fraction: 0.8  # [-] ... within this fraction of the time left; else a later contact
  posture_speed: true       # true: the mallet speed is scaled by what the arm's present configuration
                            #     gives at the mallet against the speed map's (striking) configuration there;
                            #     with reach_accel 12: hit 43/60 -> 49/60 on seeds 1000-1059, 68 -> 78 of
                            #     100 on 2000-2099 (the arm starts in the challenge's slower pose). The same
                            #     ratio scales reach_accel (the run-up): 77 -> 85 of 100 on 2000-2099
  t_max_resting: 2.0        # [s] latest contact for a puck slower than resting_speed (its run-up may be long)
  resting_speed: 0.05       # [m/s]
  quality_margin: 0.02      # [-] a new contact: the first whose predicted P(goal) (energy model quality head)
                            #     is within this of the window's best (< 0: the first feasible). Hit, seeds
                            #     1000-1699: 609 -> 614 of 700; deep starts (base x >= 1.2, seeds 1200-1699)
                            #     fail 26 % -> 17 %, near ones (x < 1.0) 14 % -> 16 %

defend:
  t_min: 0.2                # [s] earliest intercept, from now (time for the mallet to get set)
  t_max: 1.5                # [s] latest intercept, from now
  x_min: 0.76               # [m] intercept zone, puck centre x (our half; a puck stopped nearer our end
                            #     than table x -0.8 fails the defend task)
  x_max: 1.35               # [m]
  n_times: 4                # [-] intercept times spread over the zone
  n_normals: 5              # [-] contact normals around the incoming direction ...
  normal_spread: 0.6        # [rad] ... within +- this
  n_speeds: 4               # [-] mallet speeds in (0, speed_max] (plus standing still)
  n_directions: 8           # [-] mallet velocity directions
  n_refine: 5               # [-] refinement grid per velocity component around the coarse best
  path_dt: 0.04             # [s] puck path prediction step of this planner (longer horizon: coarser)
  speed_max: 0.8            # [m/s]
  vx_target: 0.0            # [m/s] post-contact vx aimed at (the puck stopped where it is met)
  vx_tolerance: 0.05        # [m/s] a post-contact vx below -this counts as toward our goal
  w_vx: 2.0                 # [s^2/m^2] weight of E[(vx - vx_target)^2]
  w_vy: 0.3                 # [s^2/m^2] weight of E[vy^2]
  w_toward: 1.0             # [-] weight of P(vx < -vx_tolerance), toward our goal
  vx_max: 0.2               # [m/s] a post-contact vx above this is too fast ...
  w_fast: 1.0               # [-] ... weight of P(vx > vx_max)
  w_effort: 0.01            # [s^2/m^2] weight of the mallet speed^2
  w_late: 0.05              # [1/s] cost per second of waiting for the intercept
  rest_x_min: 0.78          # [m] the puck should come to rest between this x ...
  rest_x_max: 1.30          # [m] ... and this (free slide of the post-contact mean)
  rest_time: 4.0            # [s] slide time for that rest position
  w_rest: 500.0             # [1/m^2] weight of the squared distance of the rest x outside that band
  reach_accel: 8.0          # [m/s^2] > 0: a contact state not reachable time-optimally with this acceleration
                            #     from the mallet's state costs w_unreached more (0: off)
  reach_time_fraction: 0.8  # [-] ... within this fraction of the time left
  w_unreached: 10.0         # [-] cost of a contact state reachable in position only
  posture_reach: true       # true: reach_accel is scaled by what the arm's present configuration gives at the
                            #     mallet against the speed map's configuration there (mean along x and y): the
                            #     arm starts in the challenge's slower pose (defend on 2000-2099: 92 -> 95)

prepare:
  t_min: 0.25               # [s] earliest contact, from now
  t_max: 1.0                # [s]
  target_x: 1.05            # [m] where the puck should end up (hit-region centre)
  target_y: 0.0             # [m]
  bank_y_min: 0.25          # [m] a puck with |y| above this is banked off the near side rim
  end_bank_x_max: 0.66      # [m] below this x the mallet cannot get behind the puck: bank off our end rim ...
  end_bank_y_min: 0.20      # [m] ... when |y| is above this (the bounce must miss our goal mouth)
  n_times: 3                # [-] contact times spread over the window (later ones reach more candidates)
  w_late: 0.1               # [m^2/s^3] cost per second of waiting for the contact
  speed_gain: 0.5           # [1/s] target puck speed per metre of path to the (mirrored) target (free damping 0.5 1/s: stops there)
  speed_min: 0.25           # [m/s]
  speed_max: 1.2            # [m/s]
  n_angles: 24              # [-] contact angles over the full circle
  n_local: 9                # [-] extra angles around the target direction ...
  local_spread: 0.6         # [rad] ... within +- this
  n_speeds: 8               # [-] mallet speeds along the normal, geometric from mallet_speed_min to mallet_speed_max
  mallet_speed_min: 0.06    # [m/s]
  mallet_speed_max: 1.5     # [m/s]
  w_var: 1.0                # [-] weight of the post-contact velocity variance
  w_vel: 0.1                # [s^2/m^2] weight of the squared error against the heuristic target velocity above
  hold_x_min: 0.73          # [m] a puck sliding to rest inside this box is left alone (the task's success box,
  hold_x_max: 1.29          # [m]     table x in (-0.8, -0.2], |y| < 0.391, less 2 cm) ...
  hold_y_abs_max: 0.37      # [m]
  aim_x_min: 0.80           # [m] ... and the box a push aims the rest position into
  aim_x_max: 1.22           # [m]
  aim_y_abs_max: 0.30       # [m]
  w_rest: 50.0              # [1/m^2] weight of the rest's squared distance outside the aim box
  w_target: 1.0             # [1/m^2] weight of the rest's squared distance to (target_x, target_y)
  w_fail: 10.0              # [-] cost of a slide into a goal, past the centre line or back into the stopped mallet
  rest_speed_scales: [0.75, 1.0, 1.25]  # [-] the rest cost is averaged over these post-contact speed factors
  max_bounces: 3            # [-] rim bounces followed in the slide to rest
  approach_cos_min: 0.2     # [-] straight approach to the contact point vs the contact normal, cosine at least
                            #     (below: the mallet would run through the puck on its way)
  mallet_x_max: 1.43        # [m] contact mallet x at most (the mallet MPC's reach: control.yaml mpc.x_max less
                            #     its bound_margin)
  stage_gain: 0.3           # [-] a contact behind the puck (straight approach blocked) this much cheaper than the best
                            #     clear one: the mallet first walks around the puck to it (moves without contact)
  stage_clearance: 0.05     # [m] walking around: kept this far outside the contact circle
  stage_step: 1.2           # [rad] walking around: angle gained per plan, at most
  stage_speed: 0.8          # [m/s] walking around: mean mallet speed
  path_dt: 0.04             # [s] puck path prediction step of this planner

pull:                       # SHOOT: a deep puck that stays deep is first pushed toward the hit-region centre
                            #   (the prepare planner with the boxes below); deep, the speed map gives 0.9-1.1 m/s
                            #   (1.7 at x 0.8): hit starts at base x >= 1.2 that move little in x fail 1 in 2
  enabled: true
  x_min: 1.18               # [m] puck x above this ...
  vx_min: -0.1              # [m/s] ... with vx above this (not coming our way on its own) ...
  speed_max: 0.5            # [m/s] ... and slower than this ...
  y_abs_max: 0.3            # [m] ... with |y| up to this is pulled (nearer a side rim the mallet cannot walk
                            #     round the puck without touching it)
  hysteresis: 0.05          # [m or m/s] added to the four bounds while a pull is on
  target_x: 1.0             # [m] where the pulled puck should come to rest ...
  target_y: 0.0             # [m]
  aim_x_min: 0.88           # [m] ... aimed into this box (a puck resting in it is left alone: shot)
  aim_x_max: 1.12           # [m]
  aim_y_abs_max: 0.25       # [m]
  no_shot_s: 0.3            # [s] a SHOOT puck with no shot this long while it slides toward our end ...
  no_shot_vx_max: -0.05     # [m/s] ... at vx below this is pulled too (hit 263 -> 264 of 300 on seeds 1000-1299,
                            #     269 -> 272 on 2000-2299; without the wait: 265, with 10 lost)

opponent:                   # the opponent's mallet (mocap OpponentMallet): shots aim past it
  enabled: true             # shots aim past the opponent; not in the tasks of agent.yaml opponent_ignored_in
  velocity_window: 0.12     # [s] recent samples fitted by a straight line (position, velocity)
  max_age: 0.2              # [s] newest sample older than this: no prediction, no blocking
  max_horizon: 1.0          # [s] longest extrapolation ahead of the newest sample
  speed_max: 3.0            # [m/s] fitted speed clipped to this
  clearance: 0.01           # [m] added to the puck + mallet radii: a path closer than that is blocked
  spread_rate: 0.1          # [m/s] the blocking distance grows this much per second of prediction
  softness: 0.01            # [m] width of the smooth step from clear to blocked
  w_block: 300.0            # [-] energy of a path through the mallet (the shooting energy's units; its
                            #     minimum sits some hundreds below the angles 30 deg away)
  shot_speed_gain: 1.3      # [-] puck speed after the shot per m/s of mallet speed (time of flight)
  damping: 0.5              # [1/s] free-slide decay for the time of flight
