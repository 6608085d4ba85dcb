# A 12-joint cable-driven arm on four CAN buses (3 CiA 402 drives each, the most that fit at
# 1 kHz: 74.5 % worst-case load per bus, limit 80 %; a 4th drive would make it 97.5 %). Simulated
# as a vertical planar chain of rods (links.model planar_chain: relative joint angles, q = 0
# stretched out horizontally), each joint driven through its own cable from a geared motor at the
# base, as eqs (1)-(3) of control_law.md. Links get lighter and shorter towards the tip (1.74 m,
# 6.15 kg in all). Per joint, the motor-cable mode sqrt(KP/I) is 250 rad/s (the paper's joints:
# 200 and 224): softer cables made TDE at 1 kHz unstable at the tip joints (measured). The
# reflected motor inertia I is 0.8-2x the link inertia M_ii(0) the joint carries (more at the three
# light tip joints): with half of it (and of KP), the mode in which the whole arm curls lagged the
# TDE (the smallest eigenvalue of (I + M(q))^-1 Mbar was 2x smaller) and tracking became sensitive
# (best 0.05-0.095 deg RMS, 0.34 deg with 10 % less Mbar; now 0.04 deg). The stiffest coupled mode
# (1.9 kHz, through the small effective link inertias) gives |lambda| h = 2.3 at T/5, inside RK4's
# stability bound (2.8); T/5 and T/20 differ by 0.002 % in case-1 RMS.
# Gravity torque with the arm horizontal (the worst case):
#   43.5 32.4 23.7 16.9 11.7 7.9 5.1 3.1 1.7 0.82 0.31 0.07 N m;
# the torque limits are 4.1-7.3x that (10-14x at the two light tip joints), and at least 1.45x the
# peak torque of the initial transient of the arm12_case1 run (study, 20 s).
name: arm12
buses:
  a: {interface: cdr_sim, channel: arm12-a, bitrate: 1000000}   # on a robot PC: socketcan / can0
  b: {interface: cdr_sim, channel: arm12-b, bitrate: 1000000}   # can1
  c: {interface: cdr_sim, channel: arm12-c, bitrate: 1000000}   # can2
  d: {interface: cdr_sim, channel: arm12-d, bitrate: 1000000}   # can3
joints:
  - name: j1
    bus: a
    driver: {protocol: cia402, node_id: 1, gear_ratio: 10.0, cia402: {rated_torque: 18.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 180.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j2
    bus: a
    driver: {protocol: cia402, node_id: 2, gear_ratio: 10.0, cia402: {rated_torque: 14.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 140.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j3
    bus: a
    driver: {protocol: cia402, node_id: 3, gear_ratio: 10.0, cia402: {rated_torque: 11.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 110.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j4
    bus: b
    driver: {protocol: cia402, node_id: 4, gear_ratio: 10.0, cia402: {rated_torque: 8.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 80.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j5
    bus: b
    driver: {protocol: cia402, node_id: 5, gear_ratio: 10.0, cia402: {rated_torque: 6.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 60.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j6
    bus: b
    driver: {protocol: cia402, node_id: 6, gear_ratio: 10.0, cia402: {rated_torque: 4.5, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 45.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j7
    bus: c
    driver: {protocol: cia402, node_id: 7, gear_ratio: 10.0, cia402: {rated_torque: 3.2, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 32.0, position_min_deg: -105, position_max_deg: 105, tracking_error_deg: 20}
  - name: j8
    bus: c
    driver: {protocol: cia402, node_id: 8, gear_ratio: 10.0, cia402: {rated_torque: 2.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 20.0, position_min_deg: -105, position_max_deg: 105, tracking_error_deg: 20}
  - name: j9
    bus: c
    driver: {protocol: cia402, node_id: 9, gear_ratio: 10.0, cia402: {rated_torque: 1.2, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 12.0, position_min_deg: -105, position_max_deg: 105, tracking_error_deg: 20}
  - name: j10
    bus: d
    driver: {protocol: cia402, node_id: 10, gear_ratio: 10.0, cia402: {rated_torque: 0.6, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 6.0, position_min_deg: -90, position_max_deg: 90, tracking_error_deg: 20}
  - name: j11
    bus: d
    driver: {protocol: cia402, node_id: 11, gear_ratio: 10.0, cia402: {rated_torque: 0.3, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 3.0, position_min_deg: -90, position_max_deg: 90, tracking_error_deg: 20}
  - name: j12
    bus: d
    driver: {protocol: cia402, node_id: 12, gear_ratio: 10.0, cia402: {rated_torque: 0.1, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 1.0, position_min_deg: -90, position_max_deg: 90, tracking_error_deg: 20}
plant:
  motor:
    inertia: [3.6, 2.56, 1.92, 1.28, 0.8, 0.44, 0.256, 0.16, 0.096, 0.052, 0.0256, 0.0096]   # I [kg m^2]
    damping: [0.72, 0.512, 0.384, 0.256, 0.16, 0.088, 0.0512, 0.032, 0.0192, 0.0104, 0.00512, 0.00192]  # Dm
  cable:
    stiffness: [2.4e5, 1.6e5, 1.2e5, 8.0e4, 4.8e4, 2.8e4, 1.6e4, 1.0e4, 6.0e3, 3.2e3, 1.6e3, 600.0]  # KP
    damping: [30.0, 6.0, 4.0, 2.5, 1.8, 1.2, 0.8, 0.5, 0.35, 0.2, 0.12, 0.05]                     # KD
  links:
    model: planar_chain
    masses: [1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.35, 0.3, 0.25, 0.2, 0.15]                    # [kg]
    lengths: [0.20, 0.19, 0.18, 0.17, 0.16, 0.15, 0.14, 0.13, 0.12, 0.11, 0.10, 0.09]          # [m]
    com_fraction: 0.5                                                                         # uniform rods
    gravity: 9.81
  friction:
    viscous: [0.5, 0.3, 0.2, 0.15, 0.1, 0.07, 0.05, 0.03, 0.02, 0.01, 0.005, 0.002]
    coulomb: [0.5, 0.04, 0.025, 0.02, 0.015, 0.012, 0.009, 0.006, 0.004, 0.003, 0.002, 0.001]
    velocity_scale: 0.01
  sensor:
    location: joint
    bits: null                # ideal, as in the paper study
  substeps: 5
