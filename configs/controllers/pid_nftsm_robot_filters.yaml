purpose: robot
# The proposed control on the robot with the estimation of the paper's form instead of the Kalman filter of
# pid_nftsm_robot.yaml: backward differences with a low-pass on the velocity and on Nhat as a whole, the
# law fed the sample's state (a prediction from the filters' lagged velocity costs more than it buys back:
# docs/accuracy.md). The gains are pid_nftsm_robot.yaml's.
type: pid_nftsm
gains:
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
  mbar: [0.15, 0.07]        # per joint: the elbow at 0.09 is 56 % of its TDE limit on this pipeline (cdr-rt margin)
estimation:
  tde_delay: 1
  velocity_filter: {order: 2, cutoff_hz: 70.0}     # Butterworth on the velocity difference
  # first order on Nhat as a whole at the old default's 50 Hz: at 150 Hz (the Kalman default's) the
  # ODrive robot oscillates (RMS after 1 s 0.11/0.58 deg, docs/accuracy.md)
  nhat_filter: {order: 1, cutoff_hz: 50.0}
