# jaxrace_node beside f1tenth_gym_ros (two agents): the simulator's topics, the true opponent
# odometry as the opponent state, the simulation's estimator settings.
jaxrace_node:
  ros__parameters:
    bundle_dir: "/tmp/jaxrace_bundle"
    scan_topic: "/scan"
    pose_topic: "/ego_racecar/odom"  # map-frame pose and body twist in one message
    pose_type: "odometry"
    twist_topic: ""
    detections_type: "none"
    opponent_topic: "/opp_racecar/odom"
    drive_topic: "/drive"
    opponent: "truth"                # or "estimator" with simulate_camera: true
    estimator_settings: "sim"
    simulate_camera: false
