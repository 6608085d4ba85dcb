purpose: robot
# The proposed control for a robot of any number of joints (every gain a scalar, broadcast to each
# joint): the paper's gains and the estimation filters of pid_nftsm_robot.yaml, with a small Mbar.
# Mbar is the one gain that depends on your robot: TDE is stable only for Mbar below a limit set by
# the joint's inertia seen through the gear (Wang et al. 2021, section 3.4); a smaller one tracks more
# weakly. `cdr-rt identify` writes a controller with Mbar per joint at 45 % of the largest stable value;
# `cdr-rt margin` checks it.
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
  eps: 0.3
  theta: 0.5
  varphi: 0.01
  # 0.02 is below the largest stable Mbar of the paper robot's joints (0.46, 0.195) and of the 6-joint
  # arm's first four (about 0.5, 0.26, 0.12, 0.048), but above its light wrist joints' (0.016, 0.0044):
  # no one value fits every robot, so measure yours before a long run (`cdr-rt identify`, `cdr-rt margin`).
  mbar: 0.02
estimation:
  tde_delay: 1
  velocity_filter: {order: 2, cutoff_hz: 70.0}
  nhat_filter: {order: 1, cutoff_hz: 50.0}
