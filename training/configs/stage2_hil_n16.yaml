# Stage 2 HIL SAC fine-tune that trains the shipped orthosis_hil_w*.onnx (issue 7), from the warm start of
# training/configs/stage2_hil_init_n16.yaml (87.5 %, used for all three severities):
#   afo-train stage2 --severity W --config training/configs/stage2_hil_n16.yaml
# Why SAC degraded the warm start before (BENCHMARKS.md ## training): Eq. 10 scores the last 10 applied actions,
# so a change of action is paid at once, while what the action buys - ankle tracking - comes 80 ms (actuator
# delay) + ~100 ms (contraction, activation) later. With one-step TD the critic learned the immediate part and
# SAC drove the mean action to u ~ 0 (assist off; the deterministic policy's Eq. 7 return fell with it).
# Here: 16-step returns (n_steps, = the 80 ms delay line) put the tracking reward of an action into its own
# target; the critics see the delay line, phase and reference (env.privileged_critic: Markov for them, the actor
# keeps the 8 device observations) and are [64, 64] (the actor, exported, stays [16, 16]); exploration noise is
# pinned small (fixed_log_std -3, Eq. 10 penalises it); lr 1e-4, ent_coef 0.005, other Table II values.
# Export: python -c "from training.fast_sac import actor_only; actor_only('RUN/checkpoints/sac_N_steps.zip', 'a8.zip')"
#         afo-export a8.zip -o P.onnx --stage orthosis --severity W --training-config training/configs/stage2_hil_n16.yaml
stage: stage2
total_steps: 20000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_n16
init_from: runs/stage2_hil_init_pc2_n16_w87.5.zip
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
