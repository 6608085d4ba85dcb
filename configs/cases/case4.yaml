# Case 4: case 1 with disturbance amplitudes 1, 5 and 10 N m (the paper's Fig. 4).
name: case4
duration: 20.0
reference: {type: smooth, amplitude_deg: 20.0, period: 4.0}
disturbance: {amplitude: 1.0, frequency_hz: 0.25}
initial: {q_deg: -0.5, qd_deg_s: -5.0, motor_deg: 0.0}
variants:
  disturbance.amplitude: [1.0, 5.0, 10.0]
