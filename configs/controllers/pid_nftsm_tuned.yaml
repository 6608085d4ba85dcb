purpose: study
# written by cdr-rt tune (paper section 3.4, on the simulator)
type: pid_nftsm
gains:
  eta1: [2.0, 2.0]
  eta2: [2.0, 2.0]
  rho1: [0.63, 0.63]
  rho2: [1.05, 1.05]
  delta: [0.005, 0.005]
  kp: [112.0, 112.0]
  ki: [8.399999999999999, 8.399999999999999]
  kd: [1.0, 1.0]
  k1: [1.0, 1.0]
  k2: [1.4, 1.4]
  beta: [0.6, 0.6]
  k3min: [2.0, 2.0]
  k3max: [20.0, 20.0]
  k3_init: null
  eps: [0.7, 0.42]
  theta: [0.5, 0.5]
  varphi: [0.01, 0.01]
  mbar: [0.105, 0.105]
estimation:
  velocity_filter: {order: 0, cutoff_hz: 100.0, damping: 0.7071067811865476}
  acceleration_filter: {order: 0, cutoff_hz: 100.0, damping: 0.7071067811865476}
  nhat_filter: {order: 0, cutoff_hz: 100.0, damping: 0.7071067811865476}
  tde_delay: 1
