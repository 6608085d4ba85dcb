# Case 1: smooth reference qd = A (1 - cos(pi t / 2)), A = 20 deg; tau_d = sin(pi t / 2).
name: case1
duration: 20.0
reference: {type: smooth, amplitude_deg: 20.0, period: 4.0}
disturbance: {amplitude: 1.0, frequency_hz: 0.25}
initial: {q_deg: -0.5, qd_deg_s: -5.0, motor_deg: 0.0}
