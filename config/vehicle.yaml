# Mock vehicle: chassis, actuators, resistance, integration and sensors.
# Plain YAML read by opm_control.vehicle (not ROS-param format). See docs/vehicle.md.
# Chassis values marked "Table 1" are Bae et al. 2019, Table 1 (the simulation of the paper);
# the rest are assumptions for a small front-wheel-drive petrol car (the Kia RAY), stated here
# so they can be changed in one place.

chassis:
  mass_kg: 1740.0                          # kg, Table 1
  yaw_inertia_kgm2: 3000.0                 # kg m^2, Table 1
  lf_m: 1.40                               # m, CG to front axle, Table 1
  lr_m: 1.65                               # m, CG to rear axle, Table 1 (wheelbase 3.05 m)
  # Per axle. Table 1 prints the unit as N/deg; 81000 N/deg (4.6e6 N/rad) is not physical for
  # a car, 81000 N/rad per axle is, so we read it as N/rad (docs/vehicle.md).
  cornering_stiffness_front_n_per_rad: 81000.0   # N/rad, Table 1
  cornering_stiffness_rear_n_per_rad: 81000.0    # N/rad, Table 1
  track_width_m: 1.40                      # m, for the four wheel speeds only
  tyre_friction: 1.0                       # -, axle lateral force saturates at mu * static load
  gravity_mps2: 9.81                       # m/s^2

resistance:
  rolling_coefficient: 0.012               # -, F = c_rr * m * g while moving
  air_density_kgpm3: 1.20                  # kg/m^3
  drag_area_m2: 0.80                       # m^2, Cd * A

steering:                                  # MDPS in angle-control mode, road-wheel angles
  max_road_wheel_angle_deg: 35.0           # deg, mechanical stop (the safety layer allows 32)
  time_constant_s: 0.10                    # s, first-order lag
  max_rate_deg_s: 40.0                     # deg/s road wheel (600 deg/s at the wheel, ratio 15)

powertrain:                                # throttle -> drive force, front-wheel drive
  max_drive_force_n: 5500.0                # N at low speed (about 3.2 m/s^2 at this mass)
  max_power_w: 57000.0                     # W, drive force <= P / v above about 10 m/s
  time_constant_s: 0.60                    # s, first-order lag of engine + transmission

brake:
  max_brake_force_n: 14000.0               # N at full brake request (about 8 m/s^2)
  time_constant_s: 0.25                    # s, first-order lag of the brake actuator
  max_pressure_bar: 120.0                  # bar, master cylinder at full brake (reported in ESP12)

mdps:
  override_torque_nm: 2.0                  # Nm, driver column torque the MDPS flags as override

integration:
  rate_hz: 200.0                           # Hz, fixed step, RK4 for the body
  blend_speed_low_mps: 1.0                 # m/s, below: kinematic bicycle only
  blend_speed_high_mps: 3.0                # m/s, above: dynamic bicycle only (linear between)
  kinematic_relax_time_s: 0.05             # s, how fast v_y and r settle to the kinematic values
  standstill_speed_mps: 0.001              # m/s, a car slower than this with no net drive is stopped

sensors:
  seed: 42                                 # one seed for every sensor (independent streams)
  imu:                                     # the ESC's inertial sensor (ESP12)
    accel_noise_std_mps2: 0.05             # m/s^2, white noise on a_x and a_y
    accel_bias_x_mps2: 0.02                # m/s^2, constant
    accel_bias_y_mps2: -0.01               # m/s^2, constant
    yaw_rate_noise_std_deg_s: 0.10         # deg/s, white noise
    yaw_rate_bias_deg_s: 0.05              # deg/s, constant
  wheel_speed:
    noise_std_mps: 0.01                    # m/s, white noise before quantisation to the DBC step
  steering_angle:
    noise_std_road_wheel_deg: 0.005        # deg road wheel (0.075 deg at the steering wheel)
  gnss:                                    # GNSS/INS pose (the paper's car: RTK-grade)
    rate_hz: 20.0                          # Hz
    position_noise_std_m: 0.02             # m, per axis
    yaw_noise_std_deg: 0.2                 # deg
    speed_noise_std_mps: 0.02              # m/s, per body axis
    yaw_rate_noise_std_deg_s: 0.1          # deg/s
