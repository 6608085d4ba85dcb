purpose: study
# Classic TDE with PD error dynamics (fallback): critically damped at 20 rad/s.
type: tde_pd
gains:
  kp: 400.0
  kd: 40.0
  mbar: [0.15, 0.15]
