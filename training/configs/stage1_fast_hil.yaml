# Stage 1 fast path on the HIL physics (MujocoPlant): behaviour cloning of the actor from driver (b) (TrackingDriver, own residual off)
# under the env's pelvis support, DAgger rounds, then SAC fine-tuning with the support annealed from 1
# to 0 (training/bc.py). Same Table II Stage 1 SAC hyperparameters except: entropy coefficient auto-tuned
# from 0.01 (not 1.0, which would swamp the ~1/step reward and erase the warm start) and a short
# critic warm-up with the actor frozen.
stage: stage1
total_steps: 30000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage1_fast_hil
anneal_residual_steps: 20000   # support 1 -> 0 over these SAC steps, then 10k steps without
bc:
  steps: 10000               # expert pairs (driver (b) in the HIL plant is ~5x slower per step)
  epochs: 30
  batch_size: 512
  learning_rate: 1.0e-3
  dagger_rounds: 1
  dagger_steps: 5000
  dagger_beta: 0.0
  log_std: -1.6              # pull the actor's log-std here (std 0.2 before tanh)
  freeze_actor_steps: 2500   # critic warm-up: actor fixed for the first SAC steps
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
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 1.0
  soleus_weakness_pct: 0.0
  physics: hil               # hil_sim MujocoPlant (Hunt-Crossley feet), the plant driver (a) runs in
