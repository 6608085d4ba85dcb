purpose: study
# Y. Wang's TDE-NFTSM (paper eq 27), same parameters as the proposed control.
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
  mbar: [0.15, 0.15]
estimation:
  tde_delay: 1
