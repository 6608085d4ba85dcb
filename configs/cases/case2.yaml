# Case 2: triangle wave +-20 deg, period 4 s (raw, as in the paper; set prefilter.type crit3 for a robot).
name: case2
duration: 20.0
reference: {type: triangle, amplitude_deg: 20.0, period: 4.0, prefilter: {type: none, bandwidth_hz: 2.0}}
disturbance: {amplitude: 1.0, frequency_hz: 0.25}
initial: {q_deg: -0.5, qd_deg_s: -5.0, motor_deg: 0.0}
