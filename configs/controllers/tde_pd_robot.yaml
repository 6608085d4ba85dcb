purpose: robot
# Classic TDE with PD error dynamics (fallback): critically damped at 20 rad/s.
# The robot form: the paper's gains with the estimation a real encoder and a real clock need
# (the same as pid_nftsm_robot.yaml), so a swap on the robot keeps the pipeline the loop was checked with.
type: tde_pd
gains:
  kp: 400.0
  kd: 40.0
  mbar: [0.15, 0.09]        # per joint, with a TDE margin (pid_nftsm_robot.yaml says why)
# the estimation of pid_nftsm_robot.yaml (kalman with torque input, the predictor, Nhat 150 Hz)
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  predict: true
  nhat_filter: {order: 1, cutoff_hz: 150.0}
