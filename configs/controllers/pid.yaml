purpose: robot
# Model-free PID with anti-windup (baseline).
type: pid
gains:
  kp: [600.0, 200.0]
  ki: [300.0, 100.0]
  kd: [30.0, 8.0]
  tau_limit: 200.0
