# Stage 1 fast path (issue 6), teacher = hil_sim.balance_driver.BalanceDriver: behaviour cloning + DAgger of
# pi_human from the muscle-only balance walker on the plant it walks on (MujocoPlant, kinematic path points,
# healthy, orthosis attached with the actuator off, NO pelvis support). The teacher runs inside the plant's
# step loop every control period, also while the student drives (its contact-phase machine follows the
# student), and labels each state with its excitations (training/bc.py collect_balance).
# SAC fine-tuning is not used here: total_steps == learning_starts, so SAC takes no gradient step and the
# saved checkpoint's actor is the cloned one (frozen anyway by freeze_actor_steps).
# (bc.weight_decay: 0.01 was tried, runs/stage1_bc_balance_v3: walks 10 s too, export parity no better.)
stage: stage1
total_steps: 1000
checkpoint_every: 1000
seed: 0
run_dir: runs/stage1_bc_balance_v2
anneal_residual_steps: 0
bc:
  teacher: balance           # BalanceDriver (default gains) instead of driver (b) TrackingDriver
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
