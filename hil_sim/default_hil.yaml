# HIL simulator defaults (afo-hil). Units SI; rates in Hz.
hil_version: 1
seed: 0

mcu:
  rate_hz: 1000.0             # sensor frames per second (all five sensor frames share one SampleId)
  status_rate_hz: 100.0       # MCU_STATUS
  heartbeat_timeout_s: 0.05   # MCU watchdog: vent when PC_HEARTBEAT stops for longer
  command_timeout_s: 0.1      # vent when ACT_COMMAND stops for longer while active
  boot_s: 0.02                # boot state after power-up / reset
  send_fsr_left: true

plant:
  kind: auto                  # auto (mujoco if it works, else playback) | mujoco | playback
  driver: ankle_muscle        # MuJoCo plant human: ankle_muscle (hil_sim.hybrid_driver: springs elsewhere, right
                              # ankle by its Hill muscles, so the soleus weakness shows) | spring (all joints sprung)
                              # ankle_muscle gains (PD, feed-forward, weak plantarflexion-side feedback):
                              # hil_sim/hybrid_driver.yaml (also read by the HIL Stage 2 training env)
  path_points: kinematic      # MuJoCo plant muscle path points: kinematic (OpenSim's moving path points moved with
                              # the joint angles, hil_sim.path_points) | joints (the conversion's slide joints; they
                              # drift up to 6.5 cm off their polynomials while walking, BENCHMARKS.md ## physics)
  playback:                   # ReferencePlaybackPlant parameters (hil_sim.plant.PlaybackParams)
    dt: 0.0005
    soleus_share: 0.55
    stiffness_nm_per_rad: 400.0
    damping_nms_per_rad: 8.0
    inertia_kgm2: 0.05
    cuff_lever_m: 0.25
  actuator:                   # the simulated pneumatic muscle (hil_sim.plant.ActuatorParams)
    delay_s: 0.08
    time_constant_s: 0.05
    max_force_n: 600.0
    moment_arm_m: 0.10

# The simulator's "true" sensors (hil_sim.sensor_models); nominal laws of INTERFACES.md §6 plus noise.
sensors:
  encoder: {offset_rad: 0.0, noise_counts: 0.5}
  loadcell: {zero_code: 0, noise_n: 0.3}
  ft: {noise_n: 0.5, noise_nm: 0.02}
  fsr_heel: {f_half_n: 600.0, noise_codes: 2.0}
  fsr_fore: {f_half_n: 600.0, noise_codes: 2.0}
  fsr_left: true

bus:
  kind: virtual               # virtual | remote (127.0.0.1 only) | real
  channel: afo-hil

demo:
  auto_reset_s: 0.3           # after a fault clears, reset the device this long later (0 = never)
  unassisted_baseline: true   # second pass with the actuator never driven, for ankle_rmse_unassisted_deg
