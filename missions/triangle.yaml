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
curriculum:
  stages:
    - {threshold_m: 3.0}
    - {threshold_m: 2.0}
    - {threshold_m: 1.0}
