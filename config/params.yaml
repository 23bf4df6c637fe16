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
    # The passenger's own presets (`pref learn DRIVE --name NAME`), validated at load; a
    # corrupt file is reported and ignored. Empty: user_presets.yaml beside state_file.
    user_presets_file: ""
    # Empty: config/opm_presets.yaml of this package.
    presets_file: ""
    # Seconds between /diagnostics messages.
    diagnostics_period: 1.0
    mcap_file: ""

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
    # The jerk limits are planned at OPM * (1 - jerk_margin): headroom for the car's tracking
    # around a plan that rides them. Measured in the multi-process closed loop (bench, urban
    # block): 0.04 left the tight turns at 98.6-99.3 % jerk compliance (aggressive, road_test);
    # 0.08 gives 99.6 %, for 0.6 % more travel time (PlannerConfig's own default: 0.04).
    jerk_margin: 0.08
    # The stop at the route's end brakes at most this share of the OPM's deceleration; the
    # rest is the controller's, to bring a car late on the plan (a brake slower than its
    # model, a heavier car) to rest at the end inside the OPM. In-process, the 2 km rural
    # road with issue 12's car (aggressive): 1.0 ended 0.3 m past with 97.7 % accel
    # compliance and a 27.6 m/s^3 jolt, 0.85 at the end with 100 % and 4.0 m/s^3, for 0.3 s
    # more plan time (PlannerConfig's own default: 1.0).
    stop_decel_fraction: 0.85
    # What the car can steer (planning/vehicle_limits.py; the wheelbase and understeer from
    # config/vehicle.yaml, the road-wheel angle and rate limits from the safety layer in
    # config/can.yaml). The reference's curvature stays within (1 - turning_margin) of the
    # turning circle (32 deg, 3.05 m: 4.9 m radius; 0.2 -> 6.1 m), and the plan's steering rate
    # within (1 - steering_rate_margin) of the safety layer's wind-up limit at its speed.
    turning_margin: 0.2
    steering_rate_margin: 0.2
    # A corner of the route tighter than that is rounded with continuous curvature; no
    # rounding may leave the route's polyline by more than this (two-sided): a route that
    # needs more is refused, naming the place (docs/planner.md, "Corners").
    max_corner_deviation_m: 3.0
    # Output resolution along the route, m.
    ds: 1.0
    # Odometry older than this (s) is not taken as the vehicle's current state.
    state_timeout: 0.5
    # Replan from the measured speed when it differs from the plan by more than this (m/s).
    speed_tolerance: 1.0
    # A replan on the same route (a new OPM) starts where the last plan has the car this long
    # (s, of the node's clock) after the request, and is published stitched to the last plan
    # (the last plan from just behind the car up to that start, then the new one), so the
    # controller's reference stays continuous. It must exceed the replan's solve time, or
    # the car passes the start before the plan arrives (logged, counted as seam_passed on
    # /diagnostics); the node lengthens it to 1.5 x the longest request-to-publication time
    # of its last 5 plans (at most 4 s). Measured in the closed-loop bench (sim time, a
    # shared 2-core machine, load average 3-7): a replan to a gentler OPM arrives 0.6-1.0 s
    # after the request (0.25-0.6 s of wall time); on a starved machine (load 9-11) the same
    # solve took up to 3.9 s. 0: plan from the car's state at the request, no stitching.
    replan_lookahead_s: 1.5
    # Build the NLP of every size (24) at start-up, before the first plan: about 3 s of CPU
    # (3-6 s of wall time on a quiet machine, 10-15 s at a load of 7-12), so that no replan
    # builds one or waits for one. Built after the first plan instead, between requests, a
    # build in progress (it cannot be interrupted) and the size a replan needed cost a lane
    # change up to 5 s at a load of 7-12 (docs/nodes.md, planner, "Answer time").
    # false: build each size when a plan first needs it.
    prebuild_nlps: true
    # QoS reliability of the sensor subscriptions (odometry): best_effort
    # connects to every publisher (a driver publishing best effort, as sensors do by ROS
    # convention, and a reliable one, as mock_vehicle and can_bridge); reliable never matches
    # a best-effort publisher (the node then logs the incompatible QoS). docs/architecture.md.
    sensor_reliability: best_effort
    diagnostics_period: 1.0
    mcap_file: ""

lane_change:
  ros__parameters:
    # The route the lanes follow (x,y[,speed_limit]); relative names are under config/routes/,
    # as the planner's route_file (run the planner with route_file "" then: it plans on what
    # this node publishes on /planning/reference_path). Open routes only. A Path carries no
    # speed limits: routes with limits below the planner's v_max_kmh lose them.
    route_file: urban_block.csv
    frame_id: map
    # Lanes: centre-to-centre width (m), how many, and which one the route runs in
    # (0 = rightmost; lane i lies (i - route_lane) * lane_width to the left of the route).
    lane_width: 3.5
    lanes: 2
    route_lane: 0
    # Below this speed (m/s) a lane change is refused (standing still, creeping).
    min_speed: 3.0
    # Share of the OPM's |a_y| and |j_y| the manoeuvre leaves free: it is designed, at the
    # car's speed, to (1 - margin) of them (controller transients, a small change of speed).
    margin: 0.2
    # The manoeuvre begins max(min_lead_m, lead_time_s * v) ahead of the car: the planner's
    # trajectory on the new path must reach the controller before the car gets there, or the
    # reference's a_y steps up when it arrives (measured in the closed loop, sim time, load
    # 5-6 on 2 cores: the new trajectory came 2.4 s after the request; with a lead of 2 s the
    # car was 5 m into the manoeuvre and the true j_y peaked at 1.9 m/s^3 over 0.1 s). The
    # node lengthens it to 1.5 x the longest time the planner took to answer one of the last
    # 5 lane changes (at most 8 s), and counts late answers (late_plans on /diagnostics).
    lead_time_s: 3.5
    min_lead_m: 10.0
    # The new path begins this far (m) behind the car, on its present lane.
    behind_m: 10.0
    # Bounds of the manoeuvre's length (m of route arc length).
    min_length: 20.0
    max_length: 300.0
    # Room (m) kept after the manoeuvre's end and the stopping distance before the route ends.
    stop_margin_m: 5.0
    # Sample spacing of the published path (m).
    spacing: 1.0
    # An older pose (s) is stale: requests are refused.
    pose_timeout_s: 0.5
    # The car must be within this of its lane's centre line (m, rad) to begin a change.
    max_offset_error: 0.75
    max_heading_error: 0.15
    # QoS reliability of the sensor subscriptions (odometry): best_effort
    # connects to every publisher (a driver publishing best effort, as sensors do by ROS
    # convention, and a reliable one, as mock_vehicle and can_bridge); reliable never matches
    # a best-effort publisher (the node then logs the incompatible QoS). docs/architecture.md.
    sensor_reliability: best_effort
    diagnostics_period: 1.0
    mcap_file: ""

can_bridge:
  ros__parameters:
    # python-can bus: interface and channel (socketcan vcan0 for the simulation, can0 on the
    # car; udp_multicast with a multicast group address as channel in the tests).
    interface: socketcan
    channel: vcan0
    # bit/s; 0 leaves it to the interface (socketcan: set with `ip link`).
    bitrate: 0
    # When the bus goes away: first retry after reconnect_min_s, doubling up to
    # reconnect_max_s (s).
    reconnect_min_s: 0.1
    reconnect_max_s: 2.0
    # Empty: config/can.yaml (DBC, rates, timeouts, safety limits).
    can_yaml: ""
    # Empty: config/vehicle.yaml. The safety layer's pedal map comes from it: on a real car
    # it must describe that car.
    vehicle_yaml: ""
    # Engage by itself once, when a command is fresh and the feedback has been healthy for 1 s
    # (tests, demo). After any disengagement or controlled stop only ~/engage engages again.
    auto_engage: false
    # OPM preset the safety layer uses until /opm/active arrives.
    initial_preset: road_test
    # frame_id of /vehicle/twist and /vehicle/imu.
    base_frame: base_link
    # Seconds of 100 Hz ticks over which the send jitter is reported.
    jitter_window_s: 10.0
    # CSV the node writes at every 100 Hz tick: t (node clock), the age of the newest command
    # (ms), the interval since the last tick (ms), engaged (0/1); empty: none.
    record_file: ""
    # Seconds between /diagnostics messages (a state change publishes at once too).
    diagnostics_period: 1.0
    mcap_file: ""

mock_vehicle:
  ros__parameters:
    # python-can bus, as can_bridge's.
    interface: socketcan
    channel: vcan0
    bitrate: 0
    reconnect_min_s: 0.1
    reconnect_max_s: 2.0
    # Empty: config/can.yaml and config/vehicle.yaml.
    can_yaml: ""
    vehicle_yaml: ""
    # Initial pose in world_frame (m, m, rad) and speed (m/s) so a drive can start on a route.
    initial_x: 0.0
    initial_y: 0.0
    initial_yaw: 0.0
    initial_speed: 0.0
    # Drive /clock from the simulation (start at 0 s); the other nodes follow it with
    # use_sim_time:=true. real_time_factor: simulated seconds per wall-clock second.
    publish_clock: false
    real_time_factor: 1.0
    # With publish_clock: after each /clock message wait for the bridge's command frame and
    # the controller's command of that instant, so simulated time runs only as fast as the
    # stack keeps up (real_time_factor is then the most it may be). A peer silent for
    # lockstep_timeout_s (wall clock) is taken as gone until it shows again.
    lockstep: false
    lockstep_timeout_s: 1.0
    # Peers (comma-separated: can_bridge, controller) the simulation waits for from its first
    # /clock, however long they take to start (then as above). Empty: each once it shows.
    lockstep_expect: ""
    # Rate of /clock (Hz of simulated time; the bridge's 100 Hz ticks follow it).
    clock_rate_hz: 100.0
    # Rate of /sim/ground_truth, /sim/ground_truth_accel and /sim/ground_truth_jerk (Hz of
    # simulated time; at most the model rate, 200 Hz).
    ground_truth_rate_hz: 100.0
    world_frame: map
    base_frame: base_link
    # Sensor noise: a factor on every noise of config/vehicle.yaml (0: exact readings), and
    # the sensors' seed (-1: the seed of vehicle.yaml).
    sensor_noise_scale: 1.0
    sensor_seed: -1
    # Dead time (s) between a command and the actuators following it, on top of the lags of
    # vehicle.yaml: robustness runs (bench/closed_loop.py --robustness).
    actuator_delay_s: 0.0
    # A car unlike the controller's model (issue 12; opm_control/vehicle/mismatch.py):
    # factors on vehicle.yaml's values (1: none), the tyre friction (0: vehicle.yaml's), the
    # pose published pose_delay_s after it was measured (stamped on publication) and a bias
    # of pose_bias_m whose direction turns once per pose_bias_period_s from a seeded angle.
    mismatch_mass: 1.0
    mismatch_cornering_front: 1.0
    mismatch_cornering_rear: 1.0
    mismatch_steering_lag: 1.0
    mismatch_powertrain_lag: 1.0
    mismatch_brake_lag: 1.0
    mismatch_drag: 1.0
    mismatch_rolling: 1.0
    mismatch_tyre_friction: 0.0
    pose_delay_s: 0.0
    pose_bias_m: 0.0
    pose_bias_period_s: 300.0
    pose_bias_seed: 0
    # Fault injection, writable at run time (ros2 param set /mock_vehicle mdps_fault true):
    mdps_fault: false           # MDPS reports a fault and stops following
    brake_fault: false          # brake reports a fault and stops following
    frame_loss: 0.0             # probability that a feedback frame is not sent
    counter_errors: 0.0         # probability that a feedback frame carries a wrong counter
    imu_noise_scale: 1.0        # factor on the IMU noise on top of sensor_noise_scale
    driver_torque: 0.0          # Nm on the column (simulated driver, + left)
    driver_brake_pedal: 0.0     # 0..1
    driver_accel_pedal: 0.0     # 0..1
    # CSV the node writes the ground truth to itself, at ground_truth_rate_hz: t, x, y, yaw,
    # v_x, v_y, yaw_rate, a_x, a_y, j_x, j_y, t_model (a record no DDS loss can thin). t is
    # the messages' stamp (the node's clock: simulated time on /clock, else the wall clock,
    # as every other record), t_model the model's own time from 0; empty: none.
    record_file: ""
    # Seconds between /diagnostics messages.
    diagnostics_period: 1.0
    mcap_file: ""

controller:
  ros__parameters:
    # Controller and estimator tuning (plain YAML); empty: config/controller.yaml.
    controller_config: ""
    # The vehicle model the controller inverts; empty: config/vehicle.yaml.
    vehicle_config: ""
    # Frame of /control/estimated_accel and /control/estimated_jerk, child frame of
    # /control/estimated_odometry; world_frame: its frame (the localisation's).
    base_frame: base_link
    world_frame: map
    # The measurements (pose, IMU, wheel speeds, steering angle, pedals) are held this long
    # (s, before each step) and handed to the estimator in stamp order: the pose comes
    # straight from the localisation, the rest a CAN bridge tick later.
    reorder_window_s: 0.02
    # Take the actual pedal positions (/vehicle/pedals: TCS13's brake, EMS12's throttle) into
    # the estimator's model aid and the longitudinal law; only from them does the controller
    # learn the map offset and the pedals' lags of a car unlike its model. Measured on the
    # real-road set (bench/results/real_roads.json): every stop within -0.02..+0.16 m of the
    # end, every goal held. Off: the controller models the pedals from its own commands.
    use_pedal_feedback: true
    # CSV the node writes its estimates to at every step: t, a_x, a_y, j_x, j_y, step_us (the
    # step's compute time); empty: none.
    record_file: ""
    # QoS reliability of the sensor subscriptions (pose, IMU, twist, steering, pedals): best_effort
    # connects to every publisher (a driver publishing best effort, as sensors do by ROS
    # convention, and a reliable one, as mock_vehicle and can_bridge); reliable never matches
    # a best-effort publisher (the node then logs the incompatible QoS). docs/architecture.md.
    sensor_reliability: best_effort
    diagnostics_period: 1.0
    mcap_file: ""
