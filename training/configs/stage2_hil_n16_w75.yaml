# Stage 2 HIL SAC run that trains the shipped orthosis_hil_w75.onnx (issue 7): the recipe of stage2_hil_n16.yaml
# (16-step returns, privileged [64, 64] critics, log-std -3, lr 1e-4) from a 75 % warm start instead of the 87.5 % one:
#   python -m training.stage2_hil_init --severity 75 --config training/configs/stage2_hil_init_n16.yaml \
#       --out runs/stage2_hil_init_pc2_n16_w75.zip
#   afo-train stage2 --severity 75 --config training/configs/stage2_hil_n16_w75.yaml
# (made with `python -m training.stage2_hil_finetune --actor-reg 0`, the same run). Shipped: the 2 500-step
# checkpoint (BENCHMARKS.md `## training`: later checkpoints drift back to the warm start's RMSE or above).
# Why a 75 % warm start: the 87.5 % one's critics learned 87.5 % values; from it SAC at 75 % first made its own
# Eq. 7 return worse (2.5k: -9.2737 vs -9.2647 on seeds 21-26) and every checkpoint's RMSE too.
stage: stage2
total_steps: 20000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_n16_w75
init_from: runs/stage2_hil_init_pc2_n16_w75.zip
sac:
  learning_rate: 1.0e-4      # linear schedule from this value (Table II: 7.3e-4; lowered for the warm start)
  gamma: 0.99
  net_arch: [16, 16]
  tau: 0.01
  train_freq: 32
  gradient_steps: 32
  batch_size: 256
  buffer_size: 50000
  learning_starts: 256       # fine-tune: few random-action steps
  ent_coef: "0.005"          # fixed and small
  fast: true                 # training.fast_sac.FastSAC (the same update as SB3's, ~3x the steps/s)
  fixed_log_std: -3.0        # exploration noise pinned small (fast_sac.fix_log_std)
  critic_net_arch: [64, 64]  # critics only
  n_steps: 16                # 16-step returns (SB3 NStepReplayBuffer)
env:
  physics: hil               # training.envs_hil_stage2.HilStage2Env
  path_points: kinematic     # moving muscle path points as OpenSim moves them (hil_sim.path_points)
  control_dt: 0.005
  physics_dt: 0.0025
  max_episode_s: 3.7
  random_init_phase: true
  fall_height_m: 0.6
  residual_scale: 0.0
  foot_sink_m: 0.0
  obs_delay_s: 0.0
  actuator_delay_s: 0.08     # the HIL plant's pneumatic actuator (hil_sim.actuator.PneumaticParams defaults)
  actuator_time_constant_s: 0.05
  actuator_max_force_n: 800.0
  soleus_weakness_pct: 75.0
  muscle: soleus_r
  reward_offset: 10.0
  fall_penalty: 0.0
  privileged_critic: true    # critics see the delay line, actuator state, phase and reference; the actor the 8 obs
