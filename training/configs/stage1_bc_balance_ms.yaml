# Stage 1 fast path as stage1_bc_balance.yaml, with the BalanceDriver teacher's gains from the robust teacher
# tuner: python -m training.bc tune-teacher --state runs/teacher_tune_ms/state.json --popsize 10
# --starts phase0,100,105 (sep-CMA-ES, cost = mean over 3 starts of 5 per s not walked + clock-time joint RMSE
# + 10 per m/s below the reference speed); best of generation 10 of 19 (cost
# 25.82, defaults 43.80). BC schedule: 30 000 pairs +
# 16 DAgger rounds of 10 000 (the stage1_bc_balance.yaml schedule; 6 rounds gave a student that walks 2.4-4.2 s).
stage: stage1
total_steps: 1000
checkpoint_every: 1000
seed: 0
run_dir: runs/stage1_bc_balance_ms16
anneal_residual_steps: 0
bc:
  teacher: balance           # BalanceDriver instead of driver (b) TrackingDriver
  teacher_gains:             # robust tuner best (full precision)
    kp_hip: 203.32794990224627
    kd_hip: 22.33179686449977
    kp_knee: 136.29360729455215
    kd_knee: 12.367611879630724
    kp_ankle: 936.545616208912
    kd_ankle: 6.841029704065002
    kp_swing_hip: 169.77327586654832
    kd_swing_hip: 16.053537166046375
    kp_torso: 4857.920038124912
    kd_torso: 381.01800999207563
    c_d: 0.8370762894453171
    c_v: 0.44644158818491736
    feedforward: 0.540761898373233
    swing_knee_extra: 0.4446462889083443
    swing_ankle_extra: 0.05326100330800054
    lead_s: 0.02765056260444668
    effort_weight: 0.0023634760833610084
    min_step: 0.4777171497435469
    stance_knee_scale: 1.2365656533162488
    torso_lean: 0.0023941068164224314
    strike_offset: 0.0007676106499706223
    phase_sync: 1.0
  steps: 30000               # teacher-driven pairs (150 s of walking from random gait phases)
  epochs: 30
  batch_size: 512
  learning_rate: 1.0e-3
  dagger_rounds: 16
  dagger_steps: 10000
  dagger_beta: 0.2           # per DAgger episode: teacher drives with this probability, else the student
  select_best: true          # keep the round whose student walks longest from phase 0 (the eval's start)
  log_std: -1.6
  freeze_actor_steps: 1000
sac:
  learning_rate: 7.3e-4
  gamma: 0.98
  net_arch: [400, 300]
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  batch_size: 256
  buffer_size: 300000
  learning_starts: 1000
  ent_coef: auto_0.01
env:
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 10.0
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 0.0        # no pelvis support at any time
  soleus_weakness_pct: 0.0
  physics: hil
  path_points: kinematic     # hil_sim.path_points (the plant BalanceDriver walks on)
  stage1_orthosis: true      # orthosis attached, actuator never commanded (as bench/physics.py balance rows)
