# AFO device controller configuration (device/config.py is the schema; `afo-device check --config`).
# Relative paths are relative to this file. Units: SI unless the key says otherwise.
config_version: 1
rate_hz: 500                      # control loop rate; sustains 1000

bus:                              # passed to can.Bus(interface=, channel=, bitrate=, **kwargs)
  interface: virtual              # socketcan | virtual | remote | pcan | ...
  channel: afo
  bitrate: null                   # e.g. 1000000 on real hardware
  kwargs: {}                      # extra interface options, e.g. {receive_own_messages: false}

policy:
  path: policies/orthosis_hil_w87.5.onnx   # Stage 2 orthosis policy, moderate (87.5 % soleus weakness), trained on the HIL plant
  sha256: d21e15aa979fd5abee29300f030debaae46a51334c1caa0eb94b32cee4664abd   # pins the artifact
  control_period_s: 0.005         # trained period (artifact checked, 5 %); the policy runs at it, action held

calibration:
  path: null                      # calibration YAML from afo-calibrate; null = identity

sensors:
  body_weight_n: 706.3            # used only without a calibration file
  fsr_f_half_n: 600.0             # FSR conductance law half-force
  loadcell_zero_code: 0
  velocity_cutoff_hz: 15.0        # 2nd-order low-pass differentiator
  left_grf: mirror                # mirror | zero | fsr
  default_stride_s: 1.1           # stride period until heel strikes measure it
  heel_strike_bw: 0.2
  mcu_rate_hz: null               # MCU sample rate; null: estimated from arrival times
  required_frames: [ENCODER, LOADCELL, FT_CUFF, FSR_RIGHT]

safety:
  command_min: 0.0
  command_max: 1.0
  max_rate_per_s: 25.0            # activation per second
  soft_start_s: 0.5
  fade_out_s: 0.3
  stale_timeout_s: 0.02
  heartbeat_timeout_s: 0.05       # MCU_STATUS
  mcu_active_grace_s: 0.1
  e2e_error_budget: 5             # CRC/counter errors tolerated per window
  e2e_error_window_s: 1.0
  bus_error_budget: 2
  bus_error_window_s: 1.0
  overrun_burst: 5                # this many overruns within the window -> fault
  overrun_window_s: 0.1
  sensor_limits:
    orthosis_angle: [-0.9, 0.7]   # rad
    cable_force: [-100.0, 830.0]  # N
    grf_r_vertical: [-0.1, 3.0]   # BW
    grf_l_vertical: [-0.1, 3.0]   # BW
  auto_start: true                # arm and start as soon as sensors and MCU are healthy

delay:
  mode: scale_shift               # scale_shift | predictive | none
  scale_shift:                    # the paper's mode; tune on the treadmill
    angle_scale: 1.0
    angle_shift_rad: 0.0
    grf_scale: 1.0
    grf_shift_bw: 0.0
  predictive:
    method: phase                 # phase | poly
    tau_s: null                   # null: calibration actuator.delay_s
    template_bins: 100
    template_alpha: 0.5
    poly_window_s: 0.04
    poly_order: 2

realtime:
  sched_fifo_priority: 0          # > 0 needs CAP_SYS_NICE / rtprio limit; use 10 on the orthosis PC (README)
  cpu_affinity: []
  mlockall: false
  gc_freeze: true
  spin_us: 300.0                  # busy-wait this long before each deadline
  warm_spin: false                # true: fill the spin with dry runs of the hot path (warm caches);
                                  # with spin_us 1000 the step ran 15-25 % faster (BENCHMARKS.md controller)
  warm_policy: true               # one policy call in the spin before each period that evaluates the
                                  # policy (no effect on outputs): the step's call 3-4x faster (BENCHMARKS.md)
  switch_interval_us: 200.0       # Python GIL switch interval (logger thread yields sooner)
  max_frames_per_cycle: 256

logging:
  enabled: true
  dir: ../out/device_logs
