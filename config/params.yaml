# Parameters of every opm_control node, in ROS 2 params-file form. This file is the defaults'
# one source: each node reads its section at start-up (so `ros2 run` without --params-file
# gets exactly these), and --ros-args -p / --params-file override them as usual.
opm_preference:
  ros__parameters:
    # Preset at first start (names in config/opm_presets.yaml), or 'custom' with the five
    # values a_x_max, a_x_min, a_y_max, j_x_max, j_y_max given as parameters too.
    preset: road_test
    # Restore the last accepted preference from state_file at start-up.
    restore_last: true
    # Empty: $ROS_HOME/opm_control/preference.yaml (ROS_HOME defaults to ~/.ros).
    state_file: ""
    # Empty: config/opm_presets.yaml of this package.
    presets_file: ""
    # Seconds between /diagnostics messages.
    diagnostics_period: 1.0

planner:
  ros__parameters:
    # Route CSV (x,y[,speed_limit] in m, m/s); relative names are under config/routes/.
    # Empty: wait for a nav_msgs/Path on /planning/reference_path.
    route_file: urban_block.csv
    closed: false
    # 'stop': come to rest at the end of the route; 'free': leave the final speed free.
    end: stop
    frame_id: map
    # Vehicle speed cap on top of the route's own limits (50 km/h: urban).
    v_max_kmh: 50.0
    # Output resolution along the route, m.
    ds: 1.0
    # Odometry older than this (s) is not taken as the vehicle's current state.
    state_timeout: 0.5
    # Replan from the measured speed when it differs from the plan by more than this (m/s).
    speed_tolerance: 1.0
    diagnostics_period: 1.0
