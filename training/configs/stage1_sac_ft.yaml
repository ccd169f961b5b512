# Stage 1, the paper's path after the warm start: SAC (Table II Stage 1) fine-tuning of the shipped BC actor
# with the Stage 1 imitation reward (Eq. 2-6, Table III), no pelvis support, on the plant it walks on.
# init_from: the BC + DAgger actor as an SB3 zip (training/reports/stage1/recover_checkpoint.py; critics
# fresh); bc.clone false: no cloning, the actor is frozen for the first freeze_actor_steps while the critics
# learn its value; exploration noise pinned at the BC log-std (sac.fixed_log_std, std 0.2 before tanh:
# the stochastic policy still walks from about half of the random start phases).
stage: stage1
total_steps: 20000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage1_sac_ft
anneal_residual_steps: 0
init_from: runs/stage1_ship/recovered.zip
bc:
  clone: false
  freeze_actor_steps: 7500
sac:
  learning_rate: 7.3e-4
  gamma: 0.98
  net_arch: [400, 300]
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  batch_size: 256
  buffer_size: 300000
  learning_starts: 2500
  ent_coef: auto_0.01
  fixed_log_std: -1.6
env:
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 10.0
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 0.0
  soleus_weakness_pct: 0.0
  physics: hil
  path_points: kinematic
  stage1_orthosis: true
