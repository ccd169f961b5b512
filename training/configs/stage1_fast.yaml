# Stage 1 fast path: behaviour cloning of the actor from the TrackingDriver, then SAC fine-tuning with
# pelvis residual support annealed from 1 to 0. Same Table II Stage 1 hyperparameters.
stage: stage1
total_steps: 1000000
checkpoint_every: 25000
seed: 0
run_dir: runs/stage1_fast
anneal_residual_steps: 500000
bc:
  steps: 20000               # TrackingDriver state/activation pairs to collect
  epochs: 30
  batch_size: 512
  learning_rate: 1.0e-3
sac:
  learning_rate: 7.3e-4
  gamma: 0.98
  net_arch: [400, 300]
  tau: 0.02
  train_freq: 64
  gradient_steps: 64
  batch_size: 256
  buffer_size: 300000
  learning_starts: 5000
  ent_coef: auto
env:
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 1.0
  soleus_weakness_pct: 0.0
