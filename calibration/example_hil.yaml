# afo-hil configuration for the calibration example (docs/img/calibration_*.png): the simulator's "true"
# sensors and actuator differ from the nominal models the device assumes (INTERFACES.md section 6), so the
# calibration the device needs is known:
#   encoder   counts_per_rev 14629 (nominal 16384): angle scale 16384 / 14629 = 1.1200; offset_rad 0.05:
#             calibration offset -0.05 rad
#   FSR       f_half_n 480 (nominal 600) and zero codes 30 / 20: GRF scale 480 / 600 * 706.3 / 714.78 = 0.7905
#             (706.3 N is the body weight the device assumes without quiet standing, 714.78 N the model's)
#   actuator  80 ms dead time, 50 ms first-order time constant
# The README figures (docs/img/calibration_*.png) come from `python -m calibration.hil_trials --docs docs/img`:
# the same true parameters (calibration.hil_trials.EXAMPLE), an unassisted and an assisted pass, fitted against
# the simulation's own profiles; it recovers all of the above (angle scale within 0.1 %, delay within 2 ms).
# The plain demo log works too, with a caveat:
#   afo-hil demo --duration 30 --plant playback --no-baseline --hil-config calibration/example_hil.yaml --out out/calib_demo
#   afo-calibrate out/calib_demo/run.mcap -o out/calib_demo/calibration.yaml --report out/calib_demo/report
# That log is assisted walking of a weakened soleus, matched against the default (healthy) reference gait:
# GRF scale, FSR zero codes and the actuator come out right, but the ankle angle scale/offset also absorb
# how weakness and assistance change the gait (afo-calibrate warns). For a sensor calibration, record a
# trial with assistance off or give --reference profiles of the same simulated condition.
hil_version: 1
seed: 7

mcu:
  rate_hz: 1000.0
  send_fsr_left: true

plant:
  kind: playback
  actuator:
    delay_s: 0.08
    time_constant_s: 0.05
    max_force_n: 600.0
    moment_arm_m: 0.10

sensors:
  encoder: {counts_per_rev: 14629, offset_rad: 0.05, noise_counts: 0.5}
  loadcell: {zero_code: 0, noise_n: 0.3}
  ft: {noise_n: 0.5, noise_nm: 0.02}
  fsr_heel: {f_half_n: 480.0, zero_code: 30, noise_codes: 2.0}
  fsr_fore: {f_half_n: 480.0, zero_code: 20, noise_codes: 2.0}
  fsr_left: true

bus:
  kind: virtual
  channel: afo-hil-calib-example

demo:
  unassisted_baseline: false
