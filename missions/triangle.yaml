# The paper's experiment: three drones from (0,0), (0,-3), (0,3) to an equilateral triangle about the origin.
# The paper's text says "side 5 m", but its target points (0,-5), (-4.33,2.5), (4.33,2.5) form a triangle of
# circumradius 5 m (side 8.66 m). This mission follows the points. See docs/missions.md.
name: triangle
origin: {lat_deg: -35.363262, lon_deg: 149.165237, alt_m: 584.0}
altitude_m: 5.0
control_period_s: 0.3
drones:
  - start_m: [0.0, 0.0]
  - start_m: [0.0, -3.0]
  - start_m: [0.0, 3.0]
formation:
  targets_m: [[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]]
  assignment: fixed
arena: {x_min_m: -10.0, x_max_m: 10.0, y_min_m: -10.0, y_max_m: 10.0}
training:
  # Train from the starts plus uniform +-0.5 m jitter (training.start_jitter_m), so the policy covers more
  # than one trajectory and `swarmctl eval` (jittered starts by default) measures 200 different episodes.
  starts: jitter
  # swarmctl's addition to the paper: the formation counts as reached (a training episode succeeds, eval and
  # fly start holding) only once every drone has stayed within the threshold for 3 s, so the policy must
  # arrive and stay, not fly through (docs/training.md).
  success_hold_s: 3.0
  # swarmctl's additions for arriving and stopping (docs/training.md, "Settling by demonstration"): training flies
  # every command through the flight's clamp and shields, as eval and fly do; and within 2 m of its target each
  # actor is also taught the braked P-controller's command (P-control toward its own target, its approach capped
  # at a speed it can still stop from after 0.8 s), weighted 2 against its critic. Far from the target the policy
  # is free: it learns to cross the other drones faster than greedy does.
  shielded: true
  bc_weight: 2.0
  bc_radius_m: 2.0
  bc_brake_lag_s: 0.8
  # swarmctl's addition for fewer shield interventions (docs/training.md, "The noise-free correction"): where the
  # separation shield would have slowed an actor's own noise-free action, the actor is taught that action with
  # only its approach to the nearest drone cut (to 0.9 times the shield's factor), its part across kept, weighted
  # 5: it learns to step aside before the shield has to act, instead of waiting for the other drone to pass.
  bc_shield_weight: 5.0
  bc_shield_target: closing
  bc_shield_margin: 0.9
# swarmctl's addition: each actor also sees the last velocity command sent to every drone, the command still in
# flight behind ArduCopter's delay. Without it a delayed copter's state is not Markov: the policy cannot tell what
# it has already asked for, and it oscillates around its target (docs/training.md, "The last command").
observation_last_command: true
dynamics:
  # The dynamics themselves are the defaults, fitted to stock ArduCopter 4.7.0-dev SITL (docs/surrogate.md).
  # Training draws each episode's acceleration, time constant and delay from these ranges, and adds telemetry
  # noise, so the policy does not lean on one exact copter (swarmctl's addition; docs/surrogate.md).
  randomize:
    max_accel_m_s2: [2.0, 3.0]
    time_constant_s: [0.35, 0.6]
    delay_s: [0.1, 0.35]
    obs_noise_m: 0.05
    obs_noise_m_s: 0.05
curriculum:
  stages:
    - {threshold_m: 3.0}
    - {threshold_m: 2.0}
    # the last stage runs at least 400 episodes, so the actors have the time to learn to settle
    - {threshold_m: 1.0, min_episodes: 400}
safety:
  # swarmctl's addition: a drone the separation shield has held for 2 s (safety.breaker_stall_s) turns right, or
  # the way it and its neighbour already lean, round that neighbour; the shields still judge every turn. Without
  # it, a policy that pushes two drones at each other gets them held apart until the episode ends (a deadlock).
  # See docs/safety.md, "The deadlock breaker".
  deadlock_breaker: right_hand
