# Stage 2 fine-tuning of the moderate (87.5 %) policy on another severity (afo-train stage2 --severity W).
# Same Table II SAC settings; weights from init_from, fresh replay buffer, linear LR restarted.
stage: stage2
total_steps: 30000
checkpoint_every: 5000
seed: 0
run_dir: runs/stage2_ft
init_from: runs/s2v1_w87.5/checkpoints/sac_40000_steps.zip   # the shipped moderate policy (orthosis_w87.5.onnx)
sac:
  learning_rate: 7.3e-4      # linear schedule from this value
  gamma: 0.99
  net_arch: [16, 16]
  tau: 0.01
  train_freq: 32
  gradient_steps: 32
  batch_size: 256
  buffer_size: 50000
  learning_starts: 1000
  ent_coef: auto
env:
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 1.0        # pelvis residual support of the tracking human driver (reported)
  foot_sink_m: 0.005         # reference pelvis lowered so the stance foot loads the floor
  obs_delay_s: 0.0
  actuator_delay_s: 0.0
  actuator_time_constant_s: 0.05
  actuator_max_force_n: 1000.0
  soleus_weakness_pct: 87.5
  muscle: soleus_r
  reward_offset: 10.0        # Eq. 7 as printed is <= -9 per step; +10 (= -w_sd) makes walking beat falling
  fall_penalty: 0.0
