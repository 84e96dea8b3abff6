# A long load: four robots in a line carry a 6 m beam (offset points 1.5 m apart) along the
# experiment's path, from (2.2, -2, 0 deg) to (12, -4, 90 deg) and back past the experiment's two
# obstacles. Inter-distances cannot hold a line (it is not rigid), so `formation.task: auto`
# picks the team-frame task (`frame`, docs/control.md). safety.team covers the line's half length
# (2.25 m) plus safety.individual, so that no robot comes near an obstacle while the centroid
# keeps its distance.
#   fleetd sim config/line4.yaml --goal 12 -4 90 --then 2.2 -2 0 --plots runs/line4
fleet: line4
rate_hz: 50                 # control loop [Hz]
robot: {offset: 0.3, wheel_radius: 0.165, track: 0.555, wheel_speed_max: 6.0, wheel_speed_min: -6.0}
robots:                     # start = robot centres, offset points l = 0.3 m ahead [m, deg]
  - {id: r1, start: {x: -0.45, y: -1.90, theta_deg: 5}}
  - {id: r2, start: {x: 1.20, y: -2.15, theta_deg: -10}}
  - {id: r3, start: {x: 2.55, y: -1.95, theta_deg: 0}}
  - {id: r4, start: {x: 4.20, y: -2.10, theta_deg: 15}}
formation:
  shape: [[-2.25, 0], [-0.75, 0], [0.75, 0], [2.25, 0]]   # a line along the formation x axis [m]
  task: auto                                   # auto | distances | frame: a line -> frame
  heading_weights: [0, 0, 0, 1]                # the heading point is the front robot r4
gains: {formation: 1.0, position: 0.5, heading: 0.5, obstacle_individual: 1.0, obstacle_team: 1.0}
safety: {individual: 0.4, team: 2.9, sensing_range: 5.0}   # [m]
stages: {enter_s2: 0.02, back_to_s1: 0.10, arrive_position: 0.05, arrive_heading_deg: 2.0, payload: auto}
obstacles:                  # the experiment's obstacles [m]
  - {circle: {center: [7.0, 0.9], radius: 0.3}}
  - {circle: {center: [9.5, -7.6], radius: 0.3}}
workspace: {x: [-5, 25], y: [-15, 15]}        # goals must lie in this rectangle [m]
