# Stage 2 HIL, SAC fine-tune with an asymmetric actor-critic (issue 7): the actor keeps the 8 device
# observations (the ONNX contract), the twin critics also see what makes the state Markov under the 80 ms
# actuator lag: the 16 commands in the actuator's delay line, its excitation/activation, the gait phase and the
# reference ankle angle/velocity (env.privileged_critic, HilStage2Env.privileged_observation). Warm start:
#   python -m training.stage2_hil_init --severity 87.5 --config training/configs/stage2_hil_init_pc.yaml \
#       --out runs/stage2_hil_init_pc_w87.5.zip
# then  afo-train stage2 --severity W --config training/configs/stage2_hil_pc.yaml
# Export: python -c "from training.fast_sac import actor_only; actor_only('RUN/checkpoints/sac_N_steps.zip', 'a8.zip')"
#         afo-export a8.zip -o P.onnx --stage orthosis --severity W --training-config training/configs/stage2_hil_pc.yaml
stage: stage2
total_steps: 20000
checkpoint_every: 2500
seed: 0
run_dir: runs/stage2_hil_pc_fixstd
init_from: runs/stage2_hil_init_pc_w87.5.zip
sac:
  learning_rate: 1.0e-4      # linear schedule from this value (Table II: 7.3e-4; lowered for the warm start)
  gamma: 0.99
  net_arch: [16, 16]
  tau: 0.01
  train_freq: 32
  gradient_steps: 32
  batch_size: 256
  buffer_size: 50000
  learning_starts: 256       # fine-tune: few random-action steps (uniform u wrecks the warm start's data)
  ent_coef: "0.005"          # fixed and small: keeps the warm start's low action noise (Eq. 10 penalises noise)
  fast: true                 # training.fast_sac.FastSAC (the same update as SB3, ~3x the steps/s)
  fixed_log_std: -3.0        # exploration noise pinned small (fast_sac.fix_log_std): Eq. 10 penalises it, and SAC removed it by switching the assist off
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
