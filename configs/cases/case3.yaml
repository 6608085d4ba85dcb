# Case 3: square wave +-20 deg, period 4 s, through the critically damped 3rd-order prefilter
# (a raw square step is not a reference a real robot gets; set prefilter.type none to compare).
name: case3
duration: 20.0
reference: {type: square, amplitude_deg: 20.0, period: 4.0, prefilter: {type: crit3, bandwidth_hz: 2.0}}
disturbance: {amplitude: 1.0, frequency_hz: 0.25}
initial: {q_deg: -0.5, qd_deg_s: -5.0, motor_deg: 0.0}
