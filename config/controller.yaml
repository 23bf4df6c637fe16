# Controller and estimator of opm_control (opm_control/control/, docs/controller.md).
# Plain YAML read by opm_control.control.ControllerConfig (not ROS-param format). SI units,
# except where a key says deg.

controller:
  rate_hz: 50.0                    # Hz, one step() per period
  # The plan is re-timed by this factor (v x lambda, a x lambda^2, jerk x lambda^3, travel
  # time / lambda): the feedback loop's room inside the OPM. 0.9875: +1.3 % travel time buys
  # 2.5 % of every acceleration limit and 3.7 % of every jerk limit.
  speed_scale: 0.9875
  plan_clock_gain_per_s: 2.0       # 1/s, pull of the plan clock towards the car's arc length
  plan_clock_min_speed_mps: 1.0    # m/s, below this plan speed the plan clock runs with time
  pose_timeout_s: 0.25             # s, pose older than this -> controlled stop (GNSS 20 Hz)
  speed_timeout_s: 0.1             # s, wheel speeds older than this -> stop (WHL_SPD11 50 Hz)
  imu_timeout_s: 0.1               # s, IMU older than this -> stop (ESP12 100 Hz)
  max_lateral_error_m: 1.5         # m, further off the path -> controlled stop
  end_distance_m: 0.5              # m before the end of the trajectory: final stop takes over
  mass_factor: 1.0                 # the controller's mass / vehicle.yaml's (robustness tests)
  # Adapt the longitudinal map to the estimator's gain theta = m_nom / m (heavier car):
  adapt_mass: true
  accel_gain_range: [0.7, 1.3]     # -, theta clamped to this
  accel_gain_step: 0.01            # -, the map is rebuilt when theta moved this much
  accel_gain_max_std: 0.01         # -, adapt only once theta is known this well (1 sigma)
  # ... and to its offset d: the car decelerates d m/s^2 more than the map says (more rolling
  # resistance or drag than vehicle.yaml, a grade), so a request inside the OPM box stays
  # inside it on the car (docs/controller.md, "Adaptive offset").
  adapt_offset: true
  accel_offset_limit_mps2: 0.3     # m/s^2, |d| used at most
  accel_offset_max_std_mps2: 0.02  # m/s^2, use d only once known this well (1 sigma)
  accel_offset_min_speed_mps: 2.0  # m/s, and take it up only above this: near rest the map
                                   # does not hold (a held brake, the rolling resistance going)
  accel_offset_fade_speed_mps: 0.2 # m/s, d fades linearly to none at rest below this (the
                                   # rolling resistance vanishes at rest)
  # A change of OPM while driving (the passenger's): the more lenient of the old and the new
  # OPM is in force until a trajectory received after the change has its transition (its
  # last stretch the new OPM's governors would clip) this much plan time behind the car;
  # then the new OPM (docs/controller.md, "Change of OPM").
  opm_transition_margin_s: 0.5     # s
  # The safety layer's rule 4 (config/can.yaml safety: accel_margin_mps2, brake_load_allowance,
  # standstill_speed_mps, opm_change_hold_s; keep them equal, test_can_safety checks): the
  # bridge reduces a pedal whose implied acceleration (nominal map, at the current speed)
  # lies outside [(1 + allowance) a_x_min - margin, a_x_max + margin] of its OPM; after a change
  # while engaged its OPM is the more lenient of the old and the new for the hold, then the
  # new one. The controller keeps its commands inside (0.01 less), so the layer never clips
  # them behind the back of the controller's pedal model (a transition longer than the
  # hold). 0: off.
  safety_accel_margin_mps2: 0.3    # m/s^2
  safety_brake_load_allowance: 0.25  # fraction of a_x_min
  safety_standstill_speed_mps: 0.1 # m/s, below it the brake side is not checked
  safety_opm_change_hold_s: 10.0   # s

lateral:                           # two-degree-of-freedom LQR with curvature preview (docs)
  # State weights: e_y [m], de_y [m/s], e_psi - e_psi_ss [rad], de_psi [rad/s],
  # delta - delta_ss [rad]; r: weight on the (commanded - steady-state) road-wheel angle [rad].
  # Feedback on measured minus expected state: gentle (it sees the estimator's noise).
  q: [20.0, 1.0, 200.0, 1.0, 0.0]
  r: 2000.0
  # Feed-forward: the preview law of this stiff design, run on the nominal model. e_y 20000
  # (was 1000): the preview no longer plans centimetres of error through slow S-bends (the
  # model's own e_y reached -3.7 cm at 2.5 m/s on adlershof_lanes); it sees no noise
  # (docs/controller.md, "Slow S-bends").
  q_ff: [20000.0, 10.0, 1000.0, 1.0, 0.0]
  r_ff: 1000.0
  # Below r_ff_weight_speed_mps r_ff follows the steady yaw gain too: r_ff(v) = r_ff
  # (min(G(v), G(r_ff_weight_speed_mps)) / G(r_ff_weight_speed_mps))^r_ff_weight_exponent,
  # so that in slow tight corners the feed-forward may steer away from the steady-state
  # angle (it costs the passenger little a_y there); 0: one weight for all speeds. 0.5
  # below 4 m/s: 0.5 r_ff at 2 m/s, near the 0.41 that 0.25 relative to 13 m/s gave (4.0
  # instead of 5.8 cm at the R 6.3 m corner exits at 2 m/s), without that schedule's stiffer
  # feed-forward at 6-11 m/s, which worsened the drive after a change of OPM
  # (docs/controller.md, "Slow tight corners"; 0.64 would be 0.41, but its preview gains at
  # 1 m/s keep 17 % at the end of the horizon).
  r_ff_weight_exponent: 0.5
  r_ff_weight_speed_mps: 4.0
  preview_s: 1.6                   # s of curvature preview (the gains decay within it:
                                   # < 3 % of the largest at its end from 6 m/s)
  # The path's curvature as the steering law reads it is averaged over this length (m; at
  # least the trajectory's sample spacing, 1 m): its slope then changes smoothly instead of
  # at every sample, and so does the steering rate (docs/controller.md). 0: linear between
  # samples.
  curvature_smoothing_m: 2.0
  # s, steering dead time in the design model. The stack's command path (the 50 Hz step to
  # the bridge's 100 Hz CAN tick to the MDPS) is 10-20 ms, but 0.02 here, measured in the
  # stack, gave 3.2 instead of 3.3 cm at the real-road corner exits and 4.8 instead of
  # 3.5 cm in the demo's corner after the change of OPM (6 m/s): off (docs/controller.md).
  dead_time_s: 0.0
  schedule_speeds_mps: [1.0, 30.0, 0.5]   # gain schedule grid: min, max, step
  max_road_wheel_angle_deg: 32.0   # deg, as the safety layer (the paper's +-32 deg)
  # Rate limit of the commanded road-wheel angle by speed: 90 % of can.yaml's safety table,
  # so the safety layer never has to clip the controller.
  rate_limit_speed_mps: [0.0, 5.0, 15.0, 30.0]
  rate_limit_windup_deg_s: [27.0, 18.0, 7.2, 2.7]
  rate_limit_unwind_deg_s: [27.0, 22.5, 10.8, 4.5]
  # The feedback's command passes a first-order filter that the LQR design includes: at low
  # speed the front axle's direct response (C_f / m per rad) far exceeds the steady yaw gain,
  # so unfiltered pose noise became lateral jerk. Time constant feedback_filter_s, scaled
  # down to none by 12.4 m/s (docs/controller.md). 0: no filter.
  feedback_filter_s: 0.2           # s
  # The feedback's weight r follows the steady yaw gain G(v) = v^2 / (L + K v^2):
  # r(v) = r (G(v) / G(weight_speed_mps))^weight_exponent; 0: one weight for all speeds.
  # Below weight_low_speed_mps it falls by a further (G(v) / G(weight_low_speed_mps))^
  # weight_low_exponent (docs/controller.md, "Slow S-bends"); 0: no further fall.
  weight_exponent: 1.0             # -
  weight_speed_mps: 13.0           # m/s, where r(v) = r
  weight_low_exponent: 1.0         # -
  weight_low_speed_mps: 4.0        # m/s
  # A car unlike its model (docs/controller.md, "A car unlike its model"). Understeer: the
  # linear bicycle needs delta = L r / v + K a_y + J dr/dt (J = I_z / L (1/C_f + 1/C_r));
  # the measured angle minus the nominal model's is regressed on (a_y, dr/dt) for (dK, dJ)
  # by recursive least squares (exponential memory), and dK v^2 kappa + dJ d(v kappa)/dt
  # is added to the steady-state angle the law regulates about.
  adapt_understeer: true
  understeer_memory_s: 20.0        # s
  understeer_min_speed_mps: 2.5    # m/s
  understeer_max_yaw_accel_rad_s2: 1.0    # rad/s^2, more is taken as a glitch
  understeer_prior_mps2_sq: 3.0    # (m/s^2)^2 of information on dK = 0 (constant pull)
  understeer_range_rad_per_mps2: [-0.004, 0.012]   # dK clamped (K_nom 0.00176)
  # |dK| up to this counts as none: the estimate's bias from transients on the nominal car
  # is ~5e-5, and the gentle feedback turns 1e-4 rad of steady angle into ~5 mm.
  understeer_dead_band_rad_per_mps2: 0.0001
  understeer_j_prior_scale: 0.1    # prior on dJ: this x understeer_prior_mps2_sq
  understeer_j_dead_band_s2: 0.002 # |dJ| up to this counts as none (J_nom 0.024 s^2)
  understeer_j_max_s2: 0.02        # |dJ| clamped
  # Steering lag: the measured angle's response to the command sent, d_delta = a (u - delta)
  # by recursive least squares; the command is pre-compensated, u' = delta + a_nom / a
  # (u - delta), so the actuator follows as the nominal lag (vehicle.yaml's) would.
  # On since the understeer estimate compares with the nonlinear single-track angle
  # (understeer_exact_nominal): before, its wander on the nominal car cost 0.05 points of
  # jerk compliance in test_control_opm_change.py and it was off. In-process, issue 12's car
  # (lags x1.5; aggressive): 0.14-0.15 s learnt of the true 0.15 s, the nominal 0.100 s kept
  # on the car as modelled; with the understeer tuning below, lateral error against the
  # localization spreewaldring 8.05 -> 4.95 cm, adlershof_lanes 7.28 -> 4.39, the urban
  # block 8.83 -> 6.42, the car as modelled unchanged (4.66-4.72, 2.67).
  adapt_steering_lag: true
  steering_lag_memory_s: 10.0      # s
  steering_lag_min_error_deg: 0.1  # deg of u - delta to learn from
  steering_lag_prior_deg_sq: 12.5  # deg^2 of information on the nominal lag
  steering_lag_range: [0.5, 3.0]   # the lag clamped to these times the nominal

longitudinal:
  kp_per_s: 0.6                    # 1/s, speed error -> acceleration
  ki_per_s2: 0.08                  # 1/s^2
  integrator_limit_mps2: 0.3       # m/s^2
  feedback_limit_mps2: 0.6         # m/s^2
  # A car behind the plan catches up with at most this share of a_x_max on top of the plan:
  # being late is allowed (spatial tracking), overshooting the plan's limits is not.
  catch_up_share: 0.1              # -
  # A car slower than the plan where it is brakes by (v / v_ref)^2 of the plan's deceleration
  # (the spatially consistent feed-forward: it keeps v / v_ref and comes to rest where the
  # plan does). Off: the plan's deceleration as it is, which took a late car to rest short of
  # the stop point, where it stood braking (docs/controller.md).
  proportional_braking: true
  tau_throttle_s: 0.6              # s, the controller's model of the powertrain lag
  tau_brake_s: 0.25                # s, of the brake lag
  # Learn both lags online from the commands and the car's pedal reports (control/lag.py: a
  # bank of first-order models, one per factor x the lag above, scored over windows of the
  # drive) and use the estimates instead (within the bank's factors). Needs the car's
  # pedal positions (the controller node's use_pedal_feedback); without them nothing changes.
  adapt_lags: true
  lag_factors: [0.6, 0.75, 0.9, 1.0, 1.1, 1.25, 1.4, 1.6, 1.8, 2.1, 2.5]
  lag_window_s: 1.0                # s per scored window (its start re-anchored to the report)
  lag_excitation: 0.02             # -, a window counts when |command - position| exceeds this
  lag_forget: 0.97                 # -, score kept per scored window
  lag_min_windows: 8               # scored windows before an estimate is used
  lag_contrast: 0.5                # -, the best score must be below this share of the mean
  dead_time_s: 0.0                 # s, extra actuator delay the feed-forward looks ahead by
  accel_margin: 0.015              # -, the governor keeps the request inside OPM * (1 - this)
  jerk_margin: 0.03                # -, and its rate inside OPM jerk * (1 - this)
  body_frame: true                 # correct for side slip: the OPM box is in the body frame
  cornering_drag: true             # feed forward the tyres' cornering drag
  stop_speed_mps: 0.05             # m/s, below this the stop law holds the brake
  hold_brake: 0.3                  # 0..1, brake held at standstill
  # The stop comes off the brake along a(v) = -sqrt(2 * stop_approach * j * v): softer than
  # the jerk the ramp may use, so the ramp keeps up and the car stops with ~no deceleration.
  stop_approach: 0.85              # -
  # The last piece of a stop: the brake hands over to a throttle that holds the drive just
  # below the rolling resistance, so the car comes to rest with almost no deceleration left.
  stop_final_jerk_share: 0.3       # -, share of the stop jerk on the final piece
  stop_final_s: 0.15               # s, duration of the final piece (> one 10 Hz sample)
  stop_final_decel_s: 0.05         # s, deceleration left at rest = this x the stop jerk
  hold_gentle_s: 0.5               # s, at rest the brake first rises at the final jerk
  stop_speed_gain_per_s: 2.0       # 1/s, the stop law's speed is pulled to the measured one
  stop_final_wait_s: 0.5           # s after the final piece: a car still rolling gets more
  # Departure from rest: the plan waits until the held brake has released so far that its
  # remaining release rate is at most depart_release x m j_x_max; meanwhile the throttle
  # preloads depart_preload x the rolling resistance (the car cannot move on it).
  depart_release: 1.0              # -
  depart_preload: 0.9              # -
  depart_timeout_s: 3.0            # s, start the plan anyway after this long
  # The stop point (the end of a trajectory that ends at rest): the stop is closed on the
  # remaining distance. Where even the OPM's stop (to its deceleration x (1 - accel_margin)
  # at its jerk, then the approach curve) would end past the point, the distance-closed stop
  # takes over from the tracking and decelerates more, up to the OPM's a_x_min minus
  # stop_point_decel_margin_mps2 (inside the safety layer's accel_margin_mps2 0.3 of
  # can.yaml) with a jerk of max(OPM j_x_max, stop_point_jerk_mps3); on plan it never acts.
  stop_point: true
  stop_point_decel_margin_mps2: 0.25   # m/s^2 beyond the OPM's deceleration, at most
  stop_point_jerk_mps3: 2.0        # m/s^3, the emergency jerk (if above the OPM's)
  stop_point_gain_per_s: 2.0       # 1/s, the law's integrated distance pulled to the measured
  # A stop with no speed measurement (all feedback stale) runs on the predicted speed; once
  # that is within its uncertainty (this share of the speed at the start + 0.3 m/s) of rest,
  # the deceleration is kept gentle, so the car comes to rest softly whenever it really does.
  blind_speed_uncertainty: 0.05    # -
  blind_creep_decel_mps2: 0.15     # m/s^2
  disturbance_observer_gain: 0.0   # 0..1, share of the measured acceleration error compensated
  disturbance_observer_tau_s: 1.0  # s
  # Lateral speed governor: never accelerate into the path ahead faster than
  # a_y_max * (1 - lateral_margin) allows (v^2 kappa over governor_horizon_s of path).
  lateral_margin: 0.01             # -
  # and keep |v^3 dkappa/ds + 2 v a kappa| <= j_y_max * (1 - this) ahead; 1 = off (measured:
  # little effect, ~60 us per step)
  lateral_jerk_margin: 1.0         # -
  governor_horizon_s: 1.2          # s
  governor_points: 12              # -

estimator:
  snap_psd_x: 0.02                 # (m/s^4)^2/Hz, white snap of the constant-jerk model
  snap_psd_y: 0.02                 # (m/s^4)^2/Hz
  accel_bias_psd: 1.0e-8           # (m/s^2)^2/s, IMU bias random walk
  yaw_jerk_psd: 0.02               # (rad/s^3)^2/Hz
  gyro_bias_psd: 1.0e-10           # (rad/s)^2/s
  pose_position_psd: 1.0e-6        # m^2/s, dead-reckoning random walk
  pose_yaw_psd: 1.0e-8             # rad^2/s
  vy_offset_psd: 1.0e-4            # (m/s)^2/s, drift of the offset of the rear-axle v_y model
  accel_noise_mps2: 0.05           # m/s^2, IMU white noise (as vehicle.yaml)
  yaw_rate_noise_deg_s: 0.10       # deg/s
  wheel_speed_noise_mps: 0.01      # m/s per wheel
  wheel_speed_resolution_mps: 0.0086806   # m/s, WHL_SPD11 step 0.03125 km/h
  pose_position_noise_m: 0.02      # m per axis
  pose_yaw_noise_deg: 0.2          # deg
  pose_speed_noise_mps: 0.02       # m/s
  zero_velocity_update_noise: 0.001   # -, standstill pseudo-measurements (m/s, m/s^2, m/s^3)
  # The pose's latency (a pose of the car that long ago, stamped on arrival): estimated from
  # the pose's yaw rate and speed against the gyro's and the wheels' history (the candidate
  # latency of least squared residual, exponentially weighted), compensated by adding the
  # dead-reckoned motion since (docs/controller.md, "A late pose").
  pose_latency_estimate: true
  pose_latency_max_s: 0.15         # s, candidates 0 .. this
  pose_latency_step_s: 0.01        # s between candidates (parabolic between them)
  pose_latency_window_s: 10.0      # s of memory of the residuals
  pose_latency_min_samples: 100    # moving poses before the estimate is used (5 s at 20 Hz)
  pose_latency_initial_s: 0.0      # s, until then
  # The estimate is used only where its cost is at most this x the cost of no latency: with
  # a timely pose the cost is flat and its minimum a few ms off, which at speed is cm.
  pose_latency_min_gain: 0.8
  # An estimate below this is not used either: on a timely pose the minimum wanders to 15-19 ms
  # with the sensors' noise (the cost 0.5-0.8 x that at 0), and compensating it cost up to
  # 2.5 cm of lateral error on the 177 m turn (in-process, 10 sensor seeds, a 20 ms command
  # path); a true 30 ms is found at 29-41 ms (0.22-0.54 x), 50 ms at 49-60 ms (0.09-0.29 x).
  pose_latency_min_s: 0.02
  # The map's gain theta = m_nom / m (a heavier car) is estimated too (random walk).
  estimate_accel_gain: true
  accel_gain_psd: 1.0e-6           # 1/s
  accel_gain_std0: 0.15            # -, initial 1-sigma
  # Longitudinal: the acceleration the actual pedal positions give through the car's map
  # (less the cornering drag) is a measurement of a_x + offset; the offset (mass, grade,
  # map error) is a random walk.
  model_aided: true
  model_accel_noise_mps2: 0.002    # m/s^2, 0.1 % pedal resolution
  model_offset_psd: 1.0e-6         # (m/s^2)^2/s
  model_min_speed_mps: 0.05        # m/s, the map holds only while the car moves
  # Pedal positions reported by the car (EMS/TCS, /vehicle/pedals) are used while both are
  # younger than pedal_timeout_s; without them the map aid, and the gain theta (the mass),
  # run on the controller's model of the positions (its commands through the actuator
  # lags), with this noise (the command path's latency is not in that model). Off: no map
  # aid and no mass adaptation without pedal feedback (a 20 % heavier car stopped 5.6 m past
  # the end of the urban block).
  pedal_timeout_s: 0.1             # s
  modelled_pedals: true
  modelled_pedal_noise_mps2: 0.02  # m/s^2
  # The model may lead the car by up to this latency (the command path: node, CAN, actuator):
  # its noise grows by this x the rate of the modelled pedal force, so ramps of the pedals,
  # where that latency makes the model wrong, hardly count and steady pedals do.
  modelled_pedal_latency_s: 0.05   # s
  # Lateral: a_y and the yaw rate are coupled through the rear axle (linear tyre):
  # v_y = l_r r - v_x (l_f m a_y - I_z r') / (L C_r), a_y = v_y' + v_x r.
  lateral_model: true
  lateral_model_noise_mps2: 0.01   # m/s^2
