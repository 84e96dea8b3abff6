# A goal behind a wall: the experiment's square of four Huskies is sent from (2.2, -2, 0 deg) to
# (14, -2, 0 deg), straight through a 9 m wall. Without a planner the team comes to rest at
# safety.team from the wall (a stall); with `planner: visibility` (the default) the centroid
# follows the shortest path around the wall inflated by safety.team + planning.margin.
#   fleetd sim config/wall.yaml --goal 14 -2 0 --plots runs/wall
fleet: wall
rate_hz: 50                 # control loop [Hz]
robot: {offset: 0.3, wheel_radius: 0.165, track: 0.555, wheel_speed_max: 6.0, wheel_speed_min: -6.0}
robots:                     # order = order of formation.shape; start: fake drivers and sim only
  - {id: r1, start: {x: 3.35, y: -0.90, theta_deg: 5}}
  - {id: r2, start: {x: 3.10, y: -3.10, theta_deg: -10}}
  - {id: r3, start: {x: 1.05, y: -2.95, theta_deg: 0}}
  - {id: r4, start: {x: 1.25, y: -1.05, theta_deg: 15}}
formation:
  shape: [[1, 1], [1, -1], [-1, -1], [-1, 1]]   # offset points in the formation frame [m]
  edges: all
  heading_weights: [0.5, 0.5, 0, 0]
gains: {formation: 1.0, position: 0.5, heading: 0.5, obstacle_individual: 1.0, obstacle_team: 1.0}
safety: {individual: 0.4, team: 2.5, sensing_range: 4.0}   # [m]
stages: {enter_s2: 0.02, back_to_s1: 0.10, arrive_position: 0.05, arrive_heading_deg: 2.0, payload: auto}
planner: visibility         # none | visibility: plan the centroid's path around the obstacles
planning: {margin: 0.5, circle_sides: 16, point_radius: 0.1}   # [m], [-], [m]
obstacles:
  - {polygon: [[7.8, -7.0], [8.2, -7.0], [8.2, 2.0], [7.8, 2.0]]}   # the wall, 0.4 m x 9 m
workspace: {x: [-5, 25], y: [-15, 15]}        # goals must lie in this rectangle [m]
