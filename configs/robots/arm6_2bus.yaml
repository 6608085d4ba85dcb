# A 6-joint cable-driven arm on two CAN buses (3 CiA 402 drives each, the most that fit at 1 kHz:
# 74.5 % worst-case load per bus, limit 80 %; a 4th drive would make it 97.5 %). Simulated as a
# vertical planar chain of rods (links.model planar_chain: relative joint angles, q = 0 stretched
# out horizontally), each joint driven through its own cable from a geared motor at the base, as
# eqs (1)-(3) of control_law.md. Links get lighter and shorter towards the tip (1.2 m, 4.85 kg in
# all); cables, motors and friction scale with the load each joint carries: the motor-cable mode
# sqrt(KP/I) is 224-274 rad/s per joint (the paper's joints: 200 and 224), the cable mode against
# the link inertia 20-100 Hz; the stiffest coupled mode gives |lambda| h = 1.7 at T/5 (RK4 is
# stable to 2.8), and T/5 and T/20 give the same case-1 RMS to 1e-6.
# Gravity torque with the arm horizontal (the worst case): 25.2 13.1 6.1 2.4 0.74 0.12 N m; the
# torque limits are 4-5.4x that (12x at the light tip joint), and at least 1.6x the peak torque of
# the initial transient of the arm6_case1 run (study, 20 s).
name: arm6
buses:
  a: {interface: cdr_sim, channel: arm6-a, bitrate: 1000000}   # on a robot PC: socketcan / can0
  b: {interface: cdr_sim, channel: arm6-b, bitrate: 1000000}   # socketcan / can1
joints:
  - name: j1
    bus: a
    driver: {protocol: cia402, node_id: 1, gear_ratio: 10.0, cia402: {rated_torque: 10.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 100.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j2
    bus: a
    driver: {protocol: cia402, node_id: 2, gear_ratio: 10.0, cia402: {rated_torque: 6.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 60.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j3
    bus: a
    driver: {protocol: cia402, node_id: 3, gear_ratio: 10.0, cia402: {rated_torque: 3.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 30.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j4
    bus: b
    driver: {protocol: cia402, node_id: 4, gear_ratio: 10.0, cia402: {rated_torque: 1.0, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 10.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j5
    bus: b
    driver: {protocol: cia402, node_id: 5, gear_ratio: 10.0, cia402: {rated_torque: 0.4, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 4.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: j6
    bus: b
    driver: {protocol: cia402, node_id: 6, gear_ratio: 10.0, cia402: {rated_torque: 0.15, position_source: joint_encoder, counts_per_rev: 131072}}
    limits: {torque: 1.5, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
plant:
  motor:
    inertia: [0.5, 0.3, 0.15, 0.06, 0.02, 0.006]          # I, reflected through the gear [kg m^2]
    damping: [0.1, 0.06, 0.03, 0.012, 0.004, 0.0012]      # Dm [N m s/rad]
  cable:
    stiffness: [3.0e4, 2.0e4, 1.0e4, 4.0e3, 1.5e3, 300.0] # KP [N m/rad]
    damping: [50.0, 15.0, 6.0, 3.0, 1.0, 0.25]            # KD [N m s/rad]
  links:
    model: planar_chain
    masses: [1.5, 1.2, 0.9, 0.6, 0.4, 0.25]               # [kg]
    lengths: [0.30, 0.26, 0.22, 0.18, 0.14, 0.10]         # [m], 1.2 m in all
    com_fraction: 0.5                                      # uniform rods
    gravity: 9.81
  friction:
    viscous: [0.5, 0.3, 0.15, 0.06, 0.02, 0.005]
    coulomb: [1.0, 0.2, 0.08, 0.03, 0.012, 0.003]
    velocity_scale: 0.01
  sensor:
    location: joint
    bits: null                # ideal, as in the paper study
  substeps: 5
