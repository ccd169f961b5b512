# Stage 2 HIL, warm-started SAC fine-tune (shipped before the kinematic path points; since then NOT shipped: on
# the kinematic-path-point model every checkpoint 2.5k-10k is worse than the warm start itself, 3.4-4.8 vs
# 2.69-2.81 deg, BENCHMARKS.md ## training; the shipped orthosis_hil_w*.onnx are SAC-trained with 16-step returns:
# stage2_hil_n16.yaml / stage2_hil_n16_w75.yaml / stage2_hil_n16_reg30_w87.5.yaml (why one-step TD failed,
# BENCHMARKS.md), and this file is the eval config of `afo-train eval stage2`). SAC from an actor cloned from a
# plantarflexion assist rule, critics pre-trained with that actor frozen
# (python -m training.stage2_hil_init --severity 87.5 --out runs/stage2_hil_init_kin_w87.5.zip), then Table II
# SAC except the learning rate (1e-4 instead of 7.3e-4: at 7.3e-4 the first actor updates undo the warm
# start, 2.9 -> 3.4 deg within 10k steps) and 10k steps; checkpoints every 2.5k, the shipped one chosen by
# the multi-start RMSE (training.envs_hil_stage2.multi_start_rmse). Same plant, driver, reward as stage2_hil.yaml.
# afo-train stage2 --severity W --config training/configs/stage2_hil_warm.yaml  (all severities start from the 87.5 % warm start)
stage: stage2
total_steps: 10000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_warm_kin
init_from: runs/stage2_hil_init_kin_w87.5.zip   # actor cloned from a plantarflexion assist rule: python -m training.stage2_hil_init --severity 87.5 --out runs/stage2_hil_init_kin_w87.5.zip
sac:
  learning_rate: 1.0e-4      # linear schedule from this value (Table II: 7.3e-4; lowered for the warm start)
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
