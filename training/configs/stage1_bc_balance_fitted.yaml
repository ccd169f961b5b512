# Stage 1 fast path as stage1_bc_balance.yaml, with the teacher on the reference fitted to this model's feet
# (bc.teacher_reference: training.reference_fit with its default FitOptions; episodes start in the env's own
# reference state, metrics on the original reference). Teacher: stance_mode vmc (BalanceDriver's virtual-model
# stance) with gains from python -m training.stage1_teacher --plain --gains-json
# training/reports/stage1_reference_fit/teacher_vmc_gains.json --fitted default --tune runs/teacher_vmc2/state.json
# --starts phase0,100,105 --popsize 10 --sigma 0.2 --workers 2, best of generation 15 (cost 22.77, start 24.86;
# state training/reports/stage1_reference_fit/teacher_tune_fitted_vmc.json). Teacher alone over phase 0 + seeds
# 100-111: 13 of 13 x 10 s, clock RMSE 18.4-19.3 deg (own cycle 13.9), own-cycle vGRF corr 0.81, 0.65 m/s.
# NOT distilled yet (22 Dec): below the bar for it (clock RMSE < ~12 deg or vGRF corr > 0.8 at >= 12 of 13 starts).
stage: stage1
total_steps: 1000
checkpoint_every: 1000
seed: 0
run_dir: runs/stage1_bc_fitted_vmc
anneal_residual_steps: 0
bc:
  teacher: balance
  teacher_gains: {stance_mode: vmc, feedforward: 1.0850908913196073, kp_hip: 627.0210784761127, kd_hip: 73.89527165513203,
    kp_knee: 358.1323457451311, kd_knee: 25.765807691238482, kp_swing_hip: 311.13384914778794, kd_swing_hip: 44.42721796605406,
    swing_knee_extra: 0.08563532353513183, swing_ankle_extra: 0.052548862544854115, stance_joint_pd: 0.5, kp_ankle: 603.854410577607,
    kd_ankle: 5.515506486612496, kp_torso: 6062.274180350247, kd_torso: 255.97311447248305, c_d: 0.9432955632266682,
    c_v: 0.5577696947472388, lead_s: 0.03536939947959523, effort_weight: 0.0026848979741873873, min_step: 0.5420913976561257,
    stance_knee_scale: 1.398824161246133, torso_lean: -0.0010450409713131416, strike_offset: 0.044558269088219575,
    phase_sync: 1.0}
  steps: 30000
  epochs: 30
  batch_size: 512
  learning_rate: 0.001
  dagger_rounds: 16
  dagger_steps: 10000
  dagger_beta: 0.2
  select_best: true
  log_std: -1.6
  freeze_actor_steps: 1000
  teacher_options:
    comp_ff_knee: 1.0804980594976337
    leg_phase: 0.0
    grf_comp: [-0.06546896323543502, 0.0, -0.027165453778619782]
  teacher_reference: default
sac:
  learning_rate: 0.00073
  gamma: 0.98
  net_arch: [400, 300]
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  batch_size: 256
  buffer_size: 300000
  learning_starts: 1000
  ent_coef: auto_0.01
env: {control_dt: 0.005, physics_dt: 0.0025, max_episode_s: 10.0, random_init_phase: true, fall_height_m: 0.6, residual_scale: 0.0,
  soleus_weakness_pct: 0.0, physics: hil, path_points: kinematic, stage1_orthosis: true}
