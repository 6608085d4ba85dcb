purpose: study
# The proposed control (Wang et al. 2021, eqs 6-19) with the paper's gains.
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
  mbar: [0.15, 0.15]
estimation:
  tde_delay: 1
