# Stage 1 (human policy), paper-faithful path: SAC from scratch, Table II Stage 1 hyperparameters.
stage: stage1
total_steps: 3000000
checkpoint_every: 50000
seed: 0
run_dir: runs/stage1
sac:
  learning_rate: 7.3e-4
  gamma: 0.98
  net_arch: [400, 300]
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  batch_size: 256
  buffer_size: 300000
  learning_starts: 10000
  ent_coef: auto
env:
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 0.0        # no support in the faithful path
  soleus_weakness_pct: 0.0
