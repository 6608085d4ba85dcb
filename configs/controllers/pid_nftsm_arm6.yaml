purpose: robot
# The proposed control (Wang et al. 2021, eqs 6-19) for the 6-joint arm (configs/robots/arm6_2bus.yaml):
# the paper's gains and the estimation filters of pid_nftsm_robot.yaml, with per joint:
#   eps   the paper's 0.5 at the base joint, 0.3 elsewhere (its second joint's value);
#   mbar  about half of the largest stable value of each joint. Largest stable Mbar, found with
#         lockstep study runs batched over Mbar (arm6_case1, 6 s, one joint varied at a time over a
#         geometric then a linear grid, the others at these values; stable = no divergence and
#         |e| < 1 deg after 1 s): 0.543 0.282 0.130 0.0498 0.0174 0.0050 (0.8-1.1x the motor inertia
#         I). All joints scaled together (20 s): tracks from 0.6x to 1.9x these values, unstable at
#         2x; with the CAN loop's one-period feedback delay and encoder steps (6 s): up to 1.6x.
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
  eps: [0.5, 0.3, 0.3, 0.3, 0.3, 0.3]
  theta: 0.5
  varphi: 0.01
  mbar: [0.25, 0.13, 0.06, 0.024, 0.008, 0.0022]
estimation:
  tde_delay: 1
  velocity_filter: {order: 2, cutoff_hz: 70.0}     # Butterworth on the velocity difference
  nhat_filter: {order: 1, cutoff_hz: 50.0}         # first order on Nhat as a whole
