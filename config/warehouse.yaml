# A fleet on a site's own map (issue 21, docs/maps.md): four Jackal-class robots carry a 1.2 m
# square load through nav2's "warehouse" map (config/maps/warehouse.yaml, the occupancy grid of
# nav2_bringup; Apache-2.0, config/maps/NOTICE.md), from the aisle at x = -5.5 m to the aisle at
# x = 2 m, around the rack between them. The map's blocked cells are known obstacles: planned
# around (the centroid keeps safety.team + planning.margin, every offset point
# safety.individual) and sensed every tick, like the configured obstacles.
#   fleetd sim config/warehouse.yaml --goal 2.04 -18 -90 --plots runs/warehouse
fleet: warehouse
rate_hz: 50                 # control loop [Hz]
robot: {offset: 0.15, wheel_radius: 0.098, track: 0.37, wheel_speed_max: 10.0, wheel_speed_min: -10.0}
robots:                     # start = robot centres, heading 90 deg (up the aisle) [m, deg]
  - {id: r1, start: {x: -6.06, y: -17.55, theta_deg: 90}}
  - {id: r2, start: {x: -4.86, y: -17.55, theta_deg: 90}}
  - {id: r3, start: {x: -4.86, y: -18.75, theta_deg: 90}}
  - {id: r4, start: {x: -6.06, y: -18.75, theta_deg: 90}}
formation:
  shape: [[0.6, 0.6], [0.6, -0.6], [-0.6, -0.6], [-0.6, 0.6]]   # offset points [m]
  edges: all
  heading_weights: [0.5, 0.5, 0, 0]
gains: {formation: 1.0, position: 0.5, heading: 0.5, obstacle_individual: 1.0, obstacle_team: 1.0}
# safety.team covers the formation's radius (0.85 m) plus safety.individual: the offset points
# keep their distance while the centroid keeps its own.
safety: {individual: 0.3, team: 1.2, sensing_range: 2.5}   # [m]
stages: {enter_s2: 0.02, back_to_s1: 0.10, arrive_position: 0.05, arrive_heading_deg: 2.0, payload: auto}
planner: visibility         # on a map: A* on the inflated grid, then a shortcut pass
planning: {margin: 0.3, point_radius: 0.1}   # [m]
map: {file: maps/warehouse.yaml, unknown: obstacle}   # relative to this file's folder
