# The whole pipeline in one process (airli_ros/core/agent.py) and the node graph
# share these choices. Positions in our base frame.
puck_model: auto          # auto (learned if params/puck_dynamics.yaml exists, else physics) | learned | physics
home_xy: [0.65, 0.0]      # [m] mallet rest point of the HOME mode (universal joint xy)
defend_rest_xy: [0.70, 0.0]  # [m] where the mallet waits when a defend plan is not valid yet
use_shooting_model: true  # false: SHOOT plans fall back to the defend/prepare planners only
planner_max_substep: 0.08 # [s] sub-step of the contact planners' own puck model (exact flow; saves time)
shoot_in_defend: false    # defend task: make SHOOT plans (a shot sends the puck out of our half: task failed)
shoot_in_prepare: false   # prepare task: make SHOOT plans (same)
prepare_in_defend: true   # defend task: make PREPARE plans (false: once the puck is stopped it is left alone)
prepare_for_shoot: true  # prepare task: a SHOOT mode that may not shoot plans PREPARE (the planner leaves a puck
                         #   coming to rest in the task's box alone; false: it goes home)
defend_for_shoot: true    # defend task: a SHOOT mode that may not shoot plans DEFEND while the puck slides toward
                          #   our end (false: it goes home; a slow puck then drifts past the task's box:
                          #   with the posture-scaled defend reach, defend on 2000-2099 95 -> 97)
defend_for_shoot_vx: 0.05 # [m/s] ... faster than this (puck vx < -this, base frame)
opponent_ignored_in: [hit]  # tasks whose far robot the shot planner ignores (contact.yaml opponent): against the hit
                          #   task's figure eight aiming past it loses shots (hit 0.85 -> 0.74 on 2000-2099), against
                          #   the baseline agent in a match it wins them (3-minute matches 7/10 -> 10/10 won)
pull_in: [hit]            # tasks in which SHOOT first pulls a deep puck toward the hit-region centre (contact.yaml
                          #   pull): hit 258 -> 263 of 300 on seeds 1000-1299, 267 -> 269 on 2000-2299; in matches
                          #   against the baseline agent 41:4 with 8 EE-violation steps against 49:4 and none
