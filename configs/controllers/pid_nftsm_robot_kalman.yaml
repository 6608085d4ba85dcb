purpose: robot
# The proposed control on the robot with a torque-driven Kalman estimator instead of the low-pass
# filters (docs/estimators.md): the applied torque is the model's input (qdd = tau/J + f, J the
# joint's inertia), Nhat low-passed as in pid_nftsm_robot.yaml. Without that Nhat filter the loop
# loses the shoulder 0.3 s after start (measured: the CAN loop in lockstep).
# Lockstep CAN loop, case 1, RMS after 1 s: 0.022/0.021 deg (filters: 0.040/0.038); with emulated
# wall-clock jitter (sim_bus.timing, seeds 0/1) 0.025/0.030 deg but max 0.09-0.10 deg (filters
# 0.06), and not yet run on the wall clock: an option, not the default.
type: pid_nftsm
gains:
  eta1: 1.0
  eta2: 1.0
  rho1: 0.9
  rho2: 1.05
  delta: 0.01
  kp: 80.0
  ki: 6.0
  kd: 1.0
  k1: 1.0
  k2: 1.0
  beta: 0.6
  k3min: 1.0
  k3max: 20.0
  eps: [0.5, 0.3]
  theta: 0.5
  varphi: 0.01
  # Mbar per joint with a TDE stability margin (cdr-rt margin configs/runs/default.yaml): the
  # pipeline's limits are ~0.46 (shoulder) and ~0.195 (elbow, motor inertia 0.2); the paper's 0.15
  # is 77 % of the elbow's limit and lost it on emulated and real wall-clock jitter. 0.09 is 46 %,
  # at no cost in the lockstep CAN loop (RMS after 1 s 0.039/0.038 deg against 0.039/0.039).
  mbar: [0.15, 0.09]
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  nhat_filter: {order: 1, cutoff_hz: 50.0}         # first order on Nhat as a whole (needed, above)
