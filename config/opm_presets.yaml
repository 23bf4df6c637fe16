# Occupant's Preference Metric (OPM) presets: the one place they are defined.
#
# OPM = {a_x_max, a_x_min, a_y_max, j_x_max, j_y_max} after Bae et al. 2019, eq. (1):
#   a_x_max  longitudinal acceleration limit       m/s^2  (> 0)
#   a_x_min  longitudinal deceleration limit       m/s^2  (< 0)
#   a_y_max  lateral acceleration limit, |a_y|     m/s^2  (> 0)
#   j_x_max  longitudinal jerk limit, |jerk_x|     m/s^3  (> 0)
#   j_y_max  lateral jerk limit, |jerk_y|          m/s^3  (> 0)
#
# "Paper" below is Bae et al., "Self-Driving like a Human driver instead of a Robocar",
# NeurIPS 2019 ML4AD. Reference numbers [n] are the paper's.

# What any OPM must respect, whatever the passenger asks for (see opm_control/opm.py).
validation:
  # Tyre-road friction on dry asphalt is about 1 g: no preference may ask for more,
  # per axis or at a corner of the G-G box.
  max_abs_accel: 9.81      # m/s^2
  # Jerk beyond this is no longer a comfort setting; actuators cannot follow it.
  max_jerk: 25.0           # m/s^3

presets:
  cautious:
    values: [0.9, -0.9, 0.9, 0.6, 0.6]
    source: >-
      Paper eq. (2), OPM #1, the cautious occupant of the simulation (Fig. 6). The paper prints
      the deceleration as +0.9; Fig. 6's caption gives -0.9.
  aggressive:
    values: [2.2, -2.5, 3.5, 1.5, 1.5]
    source: >-
      Paper eq. (3), OPM #2, "a typical aggressive driver's OPM" (Fig. 7). Also used for the
      aggressive style of the G-G diagram (Fig. 2), whose numbers the text does not list.
  road_test:
    values: [0.6, -0.6, 1.5, 0.6, 0.6]
    source: >-
      Paper Fig. 9, the real-road test with the Kia RAY, "the typical normal driving style".
  public_transport:
    values: [0.93, -0.93, 0.93, 0.6, 0.6]
    source: >-
      Paper sec. 2 and Fig. 1 (blue region), from [3] Martin & Litwhiler 2008: standing subway
      passengers keep their posture up to a constant 0.93 m/s^2, largest average jerk about
      0.6 m/s^3. The text gives no separate lateral figure; the region is taken as symmetric.
  normal:
    values: [1.96, -1.96, 3.92, 0.9, 0.9]
    source: >-
      Paper sec. 2, from [6] Bosetti et al. 2014: nominal driver preference 0.2 g longitudinal
      and 0.4 g lateral; [4] Moon & Yi 2008: braking comfort region within -2 m/s^2; jerk
      discomfort threshold "ranging up to 0.9 m/s^3".
  extremely_aggressive:
    values: [3.07, -5.08, 4.0, 2.0, 2.0]
    source: >-
      Paper sec. 2: the extremes of [4] Moon's human driving data (max 3.07, min -5.08 m/s^2),
      lateral "up to about 4 m/s^2" [6], and jerk that "typically does not exceed 2 m/s^3" [5].
