# Warm start of the Stage 2 HIL SAC run that trains the shipped orthosis_hil_w*.onnx (issue 7):
#   python -m training.stage2_hil_init --severity 87.5 --config training/configs/stage2_hil_init_n16.yaml \
#       --out runs/stage2_hil_init_pc2_n16_w87.5.zip
# The SAC actor cloned from the plantarflexion assist rule (training.stage2_hil_init), then 15 000 SAC steps
# with the actor frozen so the critics learn its values - with the settings of the fine-tune that follows
# (training/configs/stage2_hil_n16.yaml): critics that also see the actuator delay line, phase and reference
# (env.privileged_critic), [64, 64] critics (the actor, the exported network, stays Table II's [16, 16]),
# 16-step returns, exploration noise pinned at log-std -3. Same plant, driver, reward as stage2_hil.yaml.
stage: stage2
total_steps: 15000          # unused: the warm start runs its own critic_steps (default 15000)
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_init_pc2_n16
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
  ent_coef: "0.005"          # fixed and small
  critic_net_arch: [64, 64]  # critics only (the exported actor keeps [16, 16])
  n_steps: 16
  fixed_log_std: -3.0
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
  privileged_critic: true    # the critics also see the actuator delay line, phase and reference (actor: 8 device obs)
