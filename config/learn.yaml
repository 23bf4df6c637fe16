# "Drive like me": learning a passenger's OPM from a recorded drive (opm_control/learn.py,
# docs/learn.md). Plain YAML read by opm_control.learn.LearnConfig. SI units.

learn:
  # Each limit is this percentile of the peaks of the manoeuvres where it binds (the peak
  # a_x of each acceleration, the peak |a_y| of each curve, the largest |j_y| of each curve's
  # entry and exit, ...), with a bootstrap interval over the manoeuvres.
  percentile: 95.0
  confidence: 0.90                 # two-sided level of the interval
  bootstrap_samples: 2000
  bootstrap_seed: 0                # the same recording gives the same interval
  # The measurement's own error (learn.percentile_interval): the estimate read again this
  # many times with the IMU's noise added anew; the noise's upward bias on the peaks is
  # removed and its spread is in the interval (0: events resampled only, no correction).
  noise_replicates: 8
  replicate_proxy_hz: 0.6          # the smooth stand-in of the drive those replicates read
  # A drive with fewer manoeuvres than this is refused (each acceleration and braking gives
  # two longitudinal jerk events, each curve two lateral ones).
  min_accelerations: 5
  min_brakings: 5
  min_curves: 5

  # -- the recording ---------------------------------------------------------------------------
  min_rate_hz: 10.0                # slower: refused
  max_gap_s: 0.5                   # a gap between samples longer than this: refused
  saturation_samples: 5            # this many equal samples at a noisy signal's extreme: clipped
  max_abs_accel_mps2: 15.0         # |a_x| or |a_y| beyond this: wrong units or gravity
  rest_speed_mps: 0.1              # at rest below this speed...
  rest_min_s: 1.0                  # ...for at least this long (the IMU's bias is taken there)
  # At rest the horizontal accelerations are the bias and the road's grade (10 % ~ 1 m/s^2):
  # more than this and gravity was not removed (or the IMU is mounted tilted).
  max_rest_accel_mps2: 1.5
  # The speed's rate of change against a_x over the manoeuvres (least squares): 1 when both
  # are in SI units; 9.81 when a_x is in g, 3.6 when the speed is in km/h.
  units_ratio_range: [0.8, 1.25]

  # -- the estimator (offline: a Kalman filter and its RTS smoother per axis) ----------------
  # State (a, jerk), the jerk a random walk; the IMU's noise is estimated from the data. The
  # bandwidth: a wider one follows a short jerk peak better, but the largest jerk of a noisier
  # estimate is biased up by its noise. It is the widest that keeps the jerk estimate's
  # noise at jerk_noise_mps3 (0.8 Hz for 0.2 m/s^2 of IMU noise at 100 Hz), within the range.
  jerk_noise_mps3: 0.07
  smoother_min_hz: 0.3
  smoother_max_hz: 2.0
  noise_floor_mps2: 0.005          # the noise estimate is at least this

  # -- the manoeuvres --------------------------------------------------------------------------
  event_threshold_mps2: 0.3        # |a_x| (|a_y|) above this: an acceleration, braking (curve)
  event_min_s: 1.0                 # shorter: not a manoeuvre
  event_merge_s: 0.5               # two above-threshold stretches closer than this: one
  jerk_window_s: 1.5               # a manoeuvre's entry starts this long before it crosses
                                   # the threshold, its exit ends this long after
