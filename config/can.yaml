# CAN bridge configuration: which DBC, how its messages map onto opm_control's records,
# message rates and receive timeouts, and the safety layer's limits.
# Plain YAML read by opm_control.can (not ROS-param format). See docs/can.md.
#
# To drive another car: point `dbc` at its DBC and rename the messages/signals below.
# A signal entry is either the DBC signal name, or a mapping
#   {name: <DBC signal>, sign: -1, unit: "deg"}
# where `sign` flips the direction convention (ours is ISO 8855: x forward, y left, z up,
# positive angles and yaw rates to the left) and `unit` overrides the DBC's unit string.
# The codec converts every signal from its DBC unit into SI (rad, m/s, m/s^2, Nm, Pa,
# fractions 0..1 for %); see opm_control/can/codec.py UNIT_TO_SI for the known units.
# Optional logical fields may be left out; `counter` and `checksum` may be a list of
# signals, least significant part first (Hyundai WHL_SPD11 splits them into 2-bit halves).

dbc: opm_vehicle.dbc          # file under config/, or an absolute path

# Steering-wheel angle / road-wheel angle [-]. The MDPS and the SAS work in steering-wheel
# degrees; the controller and the safety layer in road-wheel radians. Assumed value for the
# Kia RAY (not published in the paper): measure lock-to-lock on the car before driving.
steering_ratio: 15.0

messages:
  # --- commands, sent by the bridge (ACU) -------------------------------------------------
  steering_command:
    name: ACU_STEER_CMD
    rate_hz: 100               # Hz
    timeout_s: 0.05            # s; receiver (vehicle) side: MDPS releases after this gap
    counter: ACU_SteerMsgCount
    checksum: ACU_SteerChksum
    checksum_algorithm: crc8_j1850
    signals:
      steering_wheel_angle: ACU_SteerAngleReq   # DBC deg, steering wheel
      enable: ACU_SteerEnable

  longitudinal_command:
    name: ACU_LONG_CMD
    rate_hz: 50                # Hz
    timeout_s: 0.1             # s; receiver side: pedals release after this gap
    counter: ACU_LongMsgCount
    checksum: ACU_LongChksum
    checksum_algorithm: crc8_j1850
    signals:
      throttle: ACU_ThrottleReq      # DBC %, -> fraction 0..1
      brake: ACU_BrakeReq            # DBC %, -> fraction 0..1
      accel: ACU_AccelReq            # m/s^2
      enable: ACU_LongEnable
      stop_request: ACU_StopReq

  # --- feedback, sent by the vehicle --------------------------------------------------------
  steering_angle:
    name: SAS11
    rate_hz: 100               # Hz
    timeout_s: 0.05            # s; bridge side: late after this gap
    counter: SAS_MsgCount
    checksum: SAS_CheckSum
    checksum_algorithm: nibble_sum
    signals:
      steering_wheel_angle: SAS_Angle   # DBC deg, steering wheel
      steering_wheel_rate: SAS_Speed    # DBC deg/s, magnitude
      valid: SAS_Valid

  wheel_speeds:
    name: WHL_SPD11
    rate_hz: 50                # Hz
    timeout_s: 0.1             # s
    counter: [WHL_SPD_AliveCounter_LSB, WHL_SPD_AliveCounter_MSB]
    checksum: [WHL_SPD_Checksum_LSB, WHL_SPD_Checksum_MSB]
    checksum_algorithm: nibble_sum
    signals:
      fl: WHL_SPD_FL                    # DBC km/h -> m/s
      fr: WHL_SPD_FR
      rl: WHL_SPD_RL
      rr: WHL_SPD_RR

  imu:
    name: ESP12
    rate_hz: 100               # Hz
    timeout_s: 0.05            # s
    counter: ESP12_AliveCounter
    checksum: ESP12_Checksum
    checksum_algorithm: nibble_sum
    signals:
      a_x: LONG_ACCEL                   # m/s^2, body x (forward)
      a_y: LAT_ACCEL                    # m/s^2, body y (left)
      yaw_rate: YAW_RATE                # DBC deg/s -> rad/s
      a_x_valid: LONG_ACCEL_STAT
      a_y_valid: LAT_ACCEL_STAT
      yaw_rate_valid: YAW_RATE_STAT
      brake_pressure: CYL_PRES          # DBC bar -> Pa

  mdps:
    name: MDPS12
    rate_hz: 100               # Hz
    timeout_s: 0.05            # s
    counter: CF_Mdps_MsgCount2
    checksum: CF_Mdps_Chksum2
    checksum_algorithm: crc8_j1850
    signals:
      driver_torque: CR_Mdps_StrColTq   # Nm, positive = left
      fault: CF_Mdps_Def
      unavailable: CF_Mdps_ToiUnavail
      active: CF_Mdps_ToiActive
      driver_override: CF_Mdps_DrvOvr
      output_torque: CR_Mdps_OutTq      # Nm

  throttle_status:
    name: EMS12
    rate_hz: 100               # Hz
    timeout_s: 0.05            # s
    counter: EMS12_MsgCount
    checksum: EMS12_Checksum
    checksum_algorithm: nibble_sum
    signals:
      driver_pedal: PV_AV_CAN           # DBC % -> fraction 0..1
      throttle: EMS_ThrottleAct         # DBC % -> fraction 0..1
      driver_pressed: EMS_DrvAccelPressed

  brake_status:
    name: TCS13
    rate_hz: 50                # Hz
    timeout_s: 0.1             # s
    counter: AliveCounterTCS
    checksum: CheckSum_TCS13
    checksum_algorithm: nibble_sum
    signals:
      brake: TCS_BrakeAct               # DBC % -> fraction 0..1
      driver_braking: DriverBraking
      standstill: StandStill
      brake_light: BrakeLight
      fault: TCS_BrakeFault

# Feedback the bridge needs before it engages and while engaged (a timeout of any of them
# disengages). Names are the keys under `messages`.
required_feedback: [steering_angle, wheel_speeds, imu, mdps, throttle_status, brake_status]

safety:
  # Steering (road wheel). The paper limits the controllable front steering angle to +-32 deg.
  max_road_wheel_angle_deg: 32.0       # deg
  # Rate limit of the requested road-wheel angle, by vehicle speed (linear interpolation,
  # held flat outside the table). "windup" = moving away from straight ahead, "unwind" =
  # towards it (unwinding may be faster, as in panda's angle-control cars).
  rate_limit:
    speed_mps: [0.0, 5.0, 15.0, 30.0]          # m/s
    windup_deg_s: [30.0, 20.0, 8.0, 3.0]       # deg/s road wheel
    unwind_deg_s: [30.0, 25.0, 12.0, 5.0]      # deg/s road wheel
  # Longest time step the rate limit grants (a late step must not allow a big jump).
  max_step_dt_s: 0.02                  # s
  # A throttle or brake request above this counts as "requested" for the both-pedals rule.
  pedal_epsilon: 0.001                 # fraction 0..1
  # Acceleration requests (and the acceleration the pedals imply at the current speed, on
  # vehicle.yaml's map) must lie within [(1 + brake_load_allowance) OPM a_x_min - margin,
  # OPM a_x_max + margin]. The brake side allows for a car heavier than the map's (load,
  # passengers): the same brake decelerates it 1/(1 + allowance) as much, and a bound
  # without it withholds braking a stop needs (a car 20 % heavier, aggressive: -2.33 m/s^2
  # where the stop needs -2.5; it came to rest 2.7 m past its end). The throttle side needs
  # none: a heavier car accelerates less than the map says, not more.
  accel_margin_mps2: 0.3               # m/s^2
  brake_load_allowance: 0.25           # fraction of a_x_min
  # A tighter OPM (a change while engaged) replaces the more lenient of the old and the new
  # this long after it arrived; a looser one applies at once. At least the planner's replan
  # lookahead (at most 4 s) plus its transition to the new limits (-2.5 -> -0.9 m/s^2 at
  # 0.6 m/s^3: 2.7 s), so that the transition the plan drives is not clipped.
  opm_change_hold_s: 10.0              # s
  # A controller command older than this is stale: controlled stop.
  command_timeout_s: 0.1               # s
  # Driver torque on the column above this is an override (besides the MDPS's own flag).
  driver_torque_override_nm: 1.5       # Nm
  # Driver accelerator pedal above this is an override (besides the EMS's pressed flag).
  driver_pedal_override: 0.05          # fraction 0..1
  # Consecutive bad frames (checksum, counter, length) of one feedback message that disengage.
  bad_frame_run_limit: 5               # frames
  # Below this speed the car counts as stopped (the brake-side acceleration check is
  # skipped there: braking a stopped car decelerates nothing).
  standstill_speed_mps: 0.1            # m/s
  # Controlled stop after a stale command: decelerate towards
  # max(OPM a_x_min, max_decel_mps2) with a jerk of at most min(OPM j_x_max, max_jerk_mps3),
  # release the MDPS, and hold the brake at standstill.
  stop:
    max_decel_mps2: -3.0               # m/s^2 (negative): never harsher than this
    max_jerk_mps3: 2.0                 # m/s^3
    hold_brake: 0.3                    # fraction 0..1 at standstill

# Feedback integrity (docs/can.md#feedback-integrity): a sliding window of failed checks per
# feedback message. A healthy CAN bus delivers no bad checksum and no wrong length at all (the
# bus's own CRC-15 rejects corrupted frames before the application sees them) and loses a
# frame only now and then (one counter skip per gap, however long the gap). A limit reached
# within the window declares the message invalid: its values are not used, /diagnostics shows
# ERROR naming it, an engaged bridge makes the controlled stop. Trusted again at the first
# clean frame clean_s after the last failed check.
integrity:
  window_s: 0.5                # s
  limits:                      # failed checks of one message within window_s
    counter: 5                 # skips + repeats: four gaps in 0.5 s are tolerated
    checksum: 2                # one bad checksum is tolerated, a second one is a faulty sender
    length: 2                  # wrong length or undecodable
    implausible: 2             # frames the plausibility rules refused
    conflict: 1                # a counter repeated with other content: a second sender that
                               # follows the car's counter (a stuck sender repeats its content)
  clean_s: 1.0                 # s without a failed check (50-100 clean frames)

# Plausibility before publication (docs/can.md#plausibility): what a car can do. Each decoded
# value against the last value used of that message, over the time between them.
plausibility:
  max_speed_mps: 70.0                  # m/s (252 km/h) per wheel
  max_accel_mps2: 15.0                 # m/s^2: 1.5 g of speed change of any wheel
  wheel_speed_margin_mps: 0.1          # m/s: noise (0.01) and quantisation (0.009) allowance
  max_steering_wheel_angle_deg: 600.0  # deg steering wheel: beyond the lock (about 540)
  max_steering_wheel_rate_deg_s: 1000.0  # deg/s steering wheel: faster than MDPS or driver
  steering_margin_deg: 0.5             # deg steering wheel: quantisation 0.1 + noise 0.075
  imu_accel_range_mps2: 10.0           # m/s^2: |a_x|, |a_y| (the DBC range is +-10.23)
  max_yaw_accel_rad_s2: 5.0            # rad/s^2 yaw acceleration
  yaw_rate_margin_deg_s: 5.0           # deg/s: noise allowance of a yaw rate change
  imu_window_s: 0.2                    # s of wheel speeds whose dv/dt a_x is compared with
  imu_accel_tolerance_mps2: 2.0        # m/s^2: |a_x - dv/dt|, |a_y - v * yaw_rate| (grade,
                                       # pitch, lag of the window under jerk, noise)
  imu_low_speed_mps: 0.5               # m/s: below, a_x may lie between dv/dt and 0 (the
                                       # deceleration ends at the halt, dv/dt a window later)
  max_pedal_rate_per_s: 30.0           # fraction/s: a pedal's travel in 33 ms at the fastest
  pedal_margin: 0.02                   # fraction
  max_torque_rate_nm_s: 500.0          # Nm/s on the column
  torque_margin_nm: 0.2                # Nm
