# Stage 2 HIL SAC run that trains the shipped orthosis_hil_w87.5.onnx (issue 7, the device default): the recipe
# of stage2_hil_n16.yaml (16-step returns, privileged [64, 64] critics, log-std -3, lr 1e-4), 10 000 steps, from a
# warm start that keeps the previous 87.5 % policy's actor (the rule clone of stage2_hil_init.yaml) and trains
# critics for it at 87.5 %, with an actor regulariser toward that actor (weight 30, `fast_sac.anchor_actor`):
#   python -m training.stage2_hil_init --severity 87.5 --config training/configs/stage2_hil_init_n16.yaml \
#       --actor-from <the previous orthosis_hil_w87.5.onnx, sha256 a36e9a57...> --out runs/stage2_hil_init_ship_n16_w87.5.zip
#   python -m training.stage2_hil_finetune --severity 87.5 --config training/configs/stage2_hil_n16_reg30_w87.5.yaml \
#       --actor-reg 30
# Shipped: the last (10 000-step) checkpoint (BENCHMARKS.md `## training`).
stage: stage2
total_steps: 10000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_n16_reg30_w87.5
init_from: runs/stage2_hil_init_ship_n16_w87.5.zip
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
  soleus_weakness_pct: 87.5
  muscle: soleus_r
  reward_offset: 10.0
  fall_penalty: 0.0
  privileged_critic: true    # critics see the delay line, actuator state, phase and reference; the actor the 8 obs
