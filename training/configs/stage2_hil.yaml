# Stage 2 (orthosis policy) on the HIL physics: hil_sim.physics_plant.MujocoPlant (Hunt-Crossley feet,
# orthosis + EFM cuff, pneumatic actuator) with the hybrid human driver hil_sim.hybrid_driver
# (springs on pelvis/hips/knees/left ankle, right ankle by its Hill muscles, healthy forces, blind to the
# orthosis; gains in hil_sim/hybrid_driver.yaml: stiff dorsiflexion feedback, weak plantarflexion feedback, so
# the weakened soleus is not made up for). Table II Stage 2 SAC.
# Severity: afo-train stage2 --severity W --config training/configs/stage2_hil.yaml  (run dir RUN_DIR_wW)
# From scratch with this driver SAC does NOT learn: the ankle collapses under the initial mean action 0.5 and
# the policy settles at u ~ 1 (ankle RMSE 45-67 deg for every checkpoint 5k-60k, also with ent_coef 0.005;
# omega 87.5). The shipped policies are warm-started: training/configs/stage2_hil_warm.yaml.
stage: stage2
total_steps: 60000
checkpoint_every: 5000
seed: 0
run_dir: runs/stage2_hil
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
