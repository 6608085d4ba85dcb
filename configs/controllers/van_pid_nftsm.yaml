purpose: study
# M. Van's PID-NFTSM, model-free form (paper eqs 20-25), the paper's parameters.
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
estimation:
  tde_delay: 1
