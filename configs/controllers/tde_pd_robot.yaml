purpose: robot
# Classic TDE with PD error dynamics (fallback): critically damped at 20 rad/s.
# The robot form: the paper's gains with the estimation a real encoder and a real clock need
# (the same as pid_nftsm_robot.yaml), so a swap on the robot keeps the pipeline the loop was checked with.
type: tde_pd
gains:
  kp: 400.0
  kd: 40.0
  mbar: [0.15, 0.09]        # per joint, with a TDE margin (pid_nftsm_robot.yaml says why)
estimation:
  tde_delay: 1
  velocity_filter: {order: 2, cutoff_hz: 70.0}
  nhat_filter: {order: 1, cutoff_hz: 50.0}
