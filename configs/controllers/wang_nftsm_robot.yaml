purpose: robot
# Y. Wang's TDE-NFTSM (paper eq 27), same parameters as the proposed control.
# The robot form: the paper's gains with the estimation a real encoder and a real clock need
# (the same as pid_nftsm_robot.yaml), so a swap on the robot keeps the pipeline the loop was checked with.
type: wang_nftsm
gains:
  eta1: 1.0
  eta2: 1.0
  rho1: 0.9
  rho2: 1.05
  delta: 0.01
  k1: 1.0
  k2: 1.0
  beta: 0.6
  mbar: [0.15, 0.09]        # per joint, with a TDE margin (pid_nftsm_robot.yaml says why)
# the estimation of pid_nftsm_robot.yaml (kalman with torque input, the predictor, Nhat 150 Hz)
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  predict: true
  nhat_filter: {order: 1, cutoff_hz: 150.0}
