# Settings of the Stage 2 HIL warm start (python -m training.stage2_hil_init --severity W --out runs/stage2_hil_init_wW.zip):
# the SAC model the cloned actor lives in and the critic warm-up run (actor frozen) - Table II SAC, fixed small
# entropy weight (the fine-tuning runs stage2_hil_warm*.yaml load these weights with init_from, so ent_coef
# must be fixed there too). Same plant, driver and reward as stage2_hil.yaml.
# Until 22 Dec the shipped orthosis_hil_w75/w87.5.onnx were the actor of the 87.5 % warm start made with this file
# (kinematic path points); the 87.5 % policy SAC-trained from it (stage2_hil_n16_reg30_w87.5.yaml) replaced them.
stage: stage2
total_steps: 15000          # unused: the warm start runs its own critic_steps (default 15000)
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_init
sac:
  learning_rate: 7.3e-4      # linear schedule from this value (Table II), over the critic warm-up
  gamma: 0.99
  net_arch: [16, 16]
  tau: 0.01
  train_freq: 32
  gradient_steps: 32
  batch_size: 256
  buffer_size: 50000
  learning_starts: 1000
  ent_coef: "0.005"          # fixed and small: keeps the warm start's low action noise (Eq. 10 penalises noise)
env:
  physics: hil               # training.envs_hil_stage2.HilStage2Env
  path_points: kinematic     # moving muscle path points as OpenSim moves them (hil_sim.path_points; 'joints': slide joints)
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6         # (the plant's own fall test: pelvis below 0.6 m or a diverged step)
  residual_scale: 0.0        # no pelvis residual in the hybrid driver (its pelvis springs are reported in hil_sim)
  foot_sink_m: 0.0
  obs_delay_s: 0.0
  actuator_delay_s: 0.08     # the HIL plant's pneumatic actuator (hil_sim.actuator.PneumaticParams defaults)
  actuator_time_constant_s: 0.05
  actuator_max_force_n: 800.0
  soleus_weakness_pct: 87.5
  muscle: soleus_r
  reward_offset: 10.0        # Eq. 7 as printed is <= -9 per step; +10 (= -w_sd) makes walking beat falling
  fall_penalty: 0.0
