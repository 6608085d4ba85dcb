purpose: robot
# The torque-driven Kalman estimator (docs/estimators.md: the applied torque is the model's input,
# qdd = tau/J + f, J the joint's inertia) with the paper's eta 1.0, Nhat low-passed at 50 Hz and no
# predictor: the estimator option from before the accuracy work, kept to compare with the default
# (pid_nftsm_robot.yaml: the same observer with eta 10, Nhat at 150 Hz and the predictor;
# docs/accuracy.md). Without the Nhat filter the loop loses the shoulder 0.3 s after start.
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
  # Mbar per joint with a TDE stability margin: pid_nftsm_robot.yaml says why
  mbar: [0.15, 0.09]
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  nhat_filter: {order: 1, cutoff_hz: 50.0}         # first order on Nhat as a whole (needed, above)
