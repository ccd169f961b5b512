# Stage 1 fast path as stage1_bc_balance.yaml, with the "upright" teacher: training.stage1_teacher.UprightBalanceDriver
# (BalanceDriver + stance-knee contact-load compensation + leg-angle phase, bc.teacher_options) and gains from
# python -m training.stage1_teacher --tune runs/teacher_upright2/state.json --starts phase0,100,105 --popsize 10
# --sigma 0.2 --workers 2 (sep-CMA-ES over TUNED_GAINS + TUNED_OPTIONS, the training.bc.teacher_cost cost), best of
# generation 1 of 5 (cost 25.17; its start point 41.16). Teacher alone over phase 0 + seeds 100-111: 13 of 13
# x 10 s, clock RMSE 21.0 deg (defaults: 9 of 13). BC schedule as stage1_bc_balance_ms.yaml.
stage: stage1
total_steps: 1000
checkpoint_every: 1000
seed: 0
run_dir: runs/stage1_bc_upright
anneal_residual_steps: 0
bc:
  teacher: balance
  teacher_gains: {kp_hip: 192.83409372874615, kd_hip: 25.94330598947643, kp_knee: 150.98542614719497,
    kd_knee: 15.29928101331333, kp_ankle: 498.91204596139386, kd_ankle: 5.304727471449877,
    kp_swing_hip: 157.0984845742817, kd_swing_hip: 13.03432521834479, kp_torso: 7895.253209664324,
    kd_torso: 485.09657242239183, c_d: 1.5056403649030399, c_v: 0.4980531122492924,
    feedforward: 0.7067218347754968, swing_knee_extra: 0.7775556377620549, swing_ankle_extra: 0.07628593046151884,
    lead_s: 0.019360681698141806, effort_weight: 0.0019764736544298006, min_step: 0.6433739497968612,
    stance_knee_scale: 1.2223708775694277, torso_lean: -0.012358140894152018, strike_offset: 0.018220113633283234,
    phase_sync: 0.9471827611994683}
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
    grf_comp: [-0.026461120872608764, 0.7374019995245609, 0.0019621845530124666]
    comp_ff_knee: 1.1201435550187153
    leg_phase: 0.5094259596256233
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
env: {control_dt: 0.005, physics_dt: 0.0025, max_episode_s: 10.0, random_init_phase: true,
  fall_height_m: 0.6, residual_scale: 0.0, soleus_weakness_pct: 0.0, physics: hil,
  path_points: kinematic, stage1_orthosis: true}
