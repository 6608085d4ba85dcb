purpose: robot
# The default: the proposed control (Wang et al. 2021, eqs 6-19) with the paper's gains except eta,
# and the estimation a real encoder and the bus's delays need (below): a 17-bit encoder and jitter make
# the raw second difference unusable for TDE (docs/accuracy.md measures each step).
type: pid_nftsm
gains:
  # eta1, eta2 (eq 6) tuned on the CAN-loop pipeline of the shipped robots (docs/accuracy.md): the
  # paper's 1.0 leaves ~0.01 deg of lag at the velocity reversals; 10 is a stiffer surface at no cost
  # in the TDE margin (it sets the error dynamics, not the TDE's loop gain).
  eta1: 10.0
  eta2: 10.0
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
  # Mbar per joint with a TDE stability margin (`cdr-rt margin RUN`, docs/accuracy.md): on this
  # pipeline the limits are 0.69/0.45 (CiA 402), 0.89/0.46 (MIT), 0.31/>0.72 (ODrive), so 0.15/0.09 is at
  # most 48 % of a limit (ODrive's shoulder); the filters of the old default had 0.46/0.195, where the
  # paper's elbow 0.15 (77 %) lost it on emulated and real wall-clock jitter.
  mbar: [0.15, 0.09]
# The estimation a real encoder and the bus's delays need (docs/accuracy.md): a Kalman filter with the
# applied torque as its model's input (qdd = tau/J + f, J the joint's inertia; cdr_rt/estimation/kalman.py),
# the law fed the state and reference at the instant its torque acts (predict: CiA 402's next SYNC, on
# arrival for MIT and ODrive; cdr_rt/estimation/predict.py), Nhat low-passed at 150 Hz (without it the
# loop loses the robot within two seconds). The filters of the paper's form (backward differences + low-pass):
# pid_nftsm_robot_filters.yaml.
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  predict: true
  nhat_filter: {order: 1, cutoff_hz: 150.0}        # first order on Nhat as a whole
