# The paper's 2-DOF cable-driven robot (control_law.md section 1), its drives reporting both encoders:
# the joint encoder as the position (TPDO1) and the motor encoder in TPDO3 (other_encoder_mapped), for the
# controllers that fuse them (controllers/pid_nftsm_robot_fused.yaml). Otherwise robots/paper_2dof.yaml.
# Motor and cable values are the paper's; the rigid part is a documented substitute
# (vertical planar 2-link arm of uniform rods): label results "substitute rigid part".
name: paper-2dof
buses:
  sim0:
    interface: cdr_sim        # the simulated robot; on a robot PC: socketcan / can0
    channel: paper-2dof
    bitrate: 1000000
joints:
  - name: shoulder
    bus: sim0
    driver:
      protocol: cia402
      node_id: 1
      gear_ratio: 10.0          # motor turns per joint turn
      # 0x6076 [N m, motor side]; a 17-bit motor encoder (0x6064) and the joint encoder (0x60E4:1),
      # which is the joint's position
      cia402: {rated_torque: 10.0, position_source: joint_encoder, other_encoder_mapped: true, counts_per_rev: 131072}
    limits: {torque: 200.0, position_min_deg: -120, position_max_deg: 120, tracking_error_deg: 20}
  - name: elbow
    bus: sim0
    driver:
      protocol: cia402
      node_id: 2
      gear_ratio: 10.0
      cia402: {rated_torque: 10.0, position_source: joint_encoder, other_encoder_mapped: true, counts_per_rev: 131072}
    limits: {torque: 200.0, position_min_deg: -150, position_max_deg: 150, tracking_error_deg: 20}
plant:
  motor:
    inertia: [0.5, 0.2]       # I   [kg m^2]
    damping: [0.1, 0.02]      # Dm  [N m s/rad]
  cable:
    stiffness: [2.0e4, 1.0e4] # KP  [N m/rad]
    damping: [50.0, 40.0]     # KD  [N m s/rad]
  links:                      # substitute rigid part
    model: planar_2r
    masses: [2.0, 1.0]
    lengths: [0.4, 0.3]
    com_fraction: 0.5
    gravity: 9.81
  friction:
    viscous: [0.5, 0.3]
    coulomb: [1.0, 0.5]
    velocity_scale: 0.01
  sensor:
    location: joint
    bits: 17                  # a 17-bit joint encoder (2^17 counts per joint turn), as on a real robot;
                              # the ideal sensor of the paper's study: robots/paper_2dof_ideal.yaml
  substeps: 5
