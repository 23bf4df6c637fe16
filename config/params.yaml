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
