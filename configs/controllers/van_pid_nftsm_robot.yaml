purpose: robot
# M. Van's PID-NFTSM, model-free form (paper eqs 20-25), the paper's parameters.
# The robot form: the paper's gains with the estimation a real encoder and a real clock need
# (the same as pid_nftsm_robot.yaml), so a swap on the robot keeps the pipeline the loop was checked with.
type: van_pid_nftsm
gains:
  th1: 1.2
  th2: 1.1111111111111112   # 1 / rho1
  mu1: 1.0
  mu2: 1.0
  k1p: 80.0
  k1i: 6.0
  k1d: 1.0
  c: [0.2, 0.15]
  a: 0.5
  k4_init: 1.0              # k3min
  adaptation: eq23
  # The robot form bounds k4hat at the proposed law's k3max (20): eq (23) only grows, and on a
  # robot it grows without end. Measured in lockstep (the default run, case 1 repeated, the
  # wall-clock timing emulation of tests/rt/test_timing_emulation.py): unbounded, k4hat passed 1600
  # by 60 s and the run latched tracking_error at 82 s (the real-time run lost the elbow at 87 s);
  # bounded at 20, 300 s at RMS after 1 s 0.062/0.044 deg, max 0.27/0.15. The study form
  # (van_pid_nftsm.yaml) keeps the paper's unbounded drift.
  k4_max: 20.0
  mbar: [0.15, 0.09]        # per joint, with a TDE margin (pid_nftsm_robot.yaml says why)
# the estimation of pid_nftsm_robot.yaml (kalman with torque input, the predictor, Nhat 150 Hz)
estimation:
  tde_delay: 1
  method: kalman
  kalman: {bandwidth_hz: 70.0, torque_input: true, inertia: [0.75, 0.4]}
  predict: true
  nhat_filter: {order: 1, cutoff_hz: 150.0}
