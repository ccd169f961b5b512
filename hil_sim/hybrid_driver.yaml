# Gains of the hybrid human driver's right ankle (hil_sim.hybrid_driver.AnkleGains), read by every user of
# the driver: afo-hil demo / serve (plant.driver: ankle_muscle), the HIL Stage 2 training env
# (training/envs_hil_stage2.py), bench.hybrid_driver. Units SI, angles rad, torques N*m (+ = dorsiflexion).
#
#   tau_demand = feedforward * s * M_ID(t_stance) * gate(load) + PD
#   PD = kp (q_ref - q) + kd (qd_ref - qd)                         when that asks for dorsiflexion (>= 0)
#      = kp_plantar (q_ref - q) + kd_plantar (qd_ref - qd)         when it asks for plantarflexion (< 0)
#
# The dorsiflexion side stays stiff (tib_ant catches the 2 BW heel strikes of the sprung walk; with a
# symmetric kp <= 150 the healthy ankle slaps into -40 deg plantarflexion). The plantarflexion side is
# weak, so stance and push-off are carried by the healthy-body feed-forward, as the paper's fixed pi_human:
# a weakened soleus is not made up for by feedback (issue 7). With symmetric kp 400 the weakness hid
# (2.2 deg healthy -> 3.0 deg at omega 93.75); see BENCHMARKS.md ## hybrid_driver for the numbers now.
ankle:
  kp: 400.0                 # N*m/rad, dorsiflexion-side feedback
  kd: 20.0                  # N*m*s/rad
  kp_plantar: 80.0          # N*m/rad, plantarflexion-side feedback (null = kp)
  kd_plantar: 4.0           # N*m*s/rad (null = kd)
  feedforward: 1.0          # multiplier on the mass-scaled reference ID moment
  min_activation: 0.01
  passive_damping: 0.5      # N*m*s/rad left on the right ankle dof
  load_gate_bw: 0.3         # > 0: feed-forward scaled by min(1, right-foot load / (this * BW))
  contact_timed: true       # ID moment indexed by the time since the right foot's touchdown
  touchdown_bw: 0.1         # right-foot load (BW) that counts as touchdown after a swing
