purpose: robot
# The proposed control (Wang et al. 2021, eqs 6-19) for the 12-joint arm (configs/robots/arm12_4bus.yaml):
# the paper's gains and the estimation filters of pid_nftsm_robot.yaml, with per joint:
#   eps   the paper's 0.5 at the base joint, 0.3 elsewhere (its second joint's value);
#   mbar  about half of the largest stable value of each joint. Largest stable Mbar, found with
#         lockstep study runs batched over Mbar (arm12_case1, 6 s, one joint varied at a time over a
#         geometric then a linear grid, the others at these values; stable = no divergence and
#         |e| < 1 deg after 1 s): 3.00 1.68 1.26 0.850 0.498 0.311 0.176 0.112 0.083 0.0435 0.0224
#         0.0089 (0.6-0.9x the motor inertia I). All joints scaled together (20 s): diverges at 1.7x
#         these values; below, tracking degrades (0.042 deg RMS at 1x, 0.053 at 0.7x, 0.62 at 0.5x:
#         too small an Mbar against the inertia of the whole arm curling lags the TDE); with the CAN
#         loop's one-period feedback delay and encoder steps (6 s): up to 1.7x.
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
  eps: [0.5, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3, 0.3]
  theta: 0.5
  varphi: 0.01
  mbar: [1.6, 0.85, 0.61, 0.41, 0.24, 0.15, 0.085, 0.054, 0.035, 0.022, 0.0108, 0.0043]
estimation:
  tde_delay: 1
  velocity_filter: {order: 2, cutoff_hz: 70.0}     # Butterworth on the velocity difference
  nhat_filter: {order: 1, cutoff_hz: 50.0}         # first order on Nhat as a whole
