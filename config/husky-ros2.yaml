# Four Clearpath Husky A200 on the stock Clearpath ROS 2 stack (Jazzy, rmw_zenoh), each with its
# own rmw_zenohd router on the robot; the fleet PC runs fleetd router, fleetd run and one
# fleet-driver --backend ros2 per robot (docs/ros2.md: topology, bring-up checklist).
#
#   fleetd router --config config/husky-ros2.yaml
#   fleetd run --config config/husky-ros2.yaml
#   fleet-driver --config config/husky-ros2.yaml --robot h1      # one per robot, h1..h4
#
# Each robot's odometry starts at its own origin when its stack starts: stand each Husky at its
# `start` pose below before starting (or restarting) its ROS 2 stack, or give the robots a common
# map frame (ros2.pose_topic, e.g. a localizer's amcl_pose).
fleet: husky
rate_hz: 50
# A200 (clearpath_control/config/a200/control.yaml): wheel_radius 0.1651 m, wheel_separation
# 0.555 m times wheel_separation_multiplier 1.875 (skid steer) = 1.04 m effective track, the same
# (v, omega) <-> wheel map as the robot's diff_drive_controller. It also limits |v| <= 1 m/s and
# |omega| <= 1 rad/s: 6 rad/s wheels = 0.99 m/s.
robot: {offset: 0.3, wheel_radius: 0.1651, track: 1.04, wheel_speed_max: 6.0, wheel_speed_min: -6.0}
ros2:                       # fleet-wide; each robot overrides namespace and connect
  transport: rmw_zenoh      # rmw_zenoh | bridge (DDS robots with zenoh-bridge-ros2dds)
  domain_id: 0
  distro: jazzy
  cmd_topic: cmd_vel        # twist_mux "external" input, lowest priority: joystick wins
  cmd_type: TwistStamped
  odom_topic: platform/odom/filtered
  estop_topic: platform/emergency_stop   # the robot's e-stop: the daemon holds the fleet
  odom_timeout_ms: 10000    # the driver waits this long for the first odometry
  odom_stale_ms: 200        # at most watchdog.pose_timeout_ms (200)
robots:                     # order = order of formation.shape
  - {id: h1, start: {x: 3.35, y: -0.90, theta_deg: 5},
     ros2: {namespace: a200_0001, connect: ["tcp/10.0.0.11:7447"]}}
  - {id: h2, start: {x: 3.10, y: -3.10, theta_deg: -10},
     ros2: {namespace: a200_0002, connect: ["tcp/10.0.0.12:7447"]}}
  - {id: h3, start: {x: 1.05, y: -2.95, theta_deg: 0},
     ros2: {namespace: a200_0003, connect: ["tcp/10.0.0.13:7447"]}}
  - {id: h4, start: {x: 1.25, y: -1.05, theta_deg: 15},
     ros2: {namespace: a200_0004, connect: ["tcp/10.0.0.14:7447"]}}
formation:
  shape: [[1, 1], [1, -1], [-1, -1], [-1, 1]]   # offset points in the formation frame [m]
  edges: all
  heading_weights: [0.5, 0.5, 0, 0]
gains: {formation: 1.0, position: 0.5, heading: 0.5, obstacle_individual: 1.0, obstacle_team: 1.0}
safety: {individual: 0.4, team: 2.5, sensing_range: 4.0}   # [m]
obstacles:
  - {circle: {center: [7.0, 0.9], radius: 0.3}}
workspace: {x: [-5, 25], y: [-15, 15]}
driver: {rate_hz: 50, cmd_timeout_ms: 300, backend: ros2}
# The fleet's own router moves aside to 7448: rmw_zenohd (a ROS 2 desktop on this PC) keeps its
# default 7447. Every fleet process on this PC connects to it on loopback.
zenoh:
  mode: client
  connect: ["tcp/127.0.0.1:7448"]
  router_listen: ["tcp/127.0.0.1:7448"]
