# A template for your own robot on SocketCAN: N joints on several buses, no simulation.
# Copy it, set one entry per joint, check it (`cdr-rt check THIS.yaml`), probe the buses
# (`cdr-rt probe --bus socketcan:can0`) before enabling anything. The control laws are per
# joint and need no rigid-body model: a robot on hardware needs no `plant` section (a study,
# the margin tool or a cdr_sim bus simulate the robot and do need one).
# A controller for any number of joints: configs/controllers/pid_nftsm_generic.yaml (scalar gains,
# a small Mbar; `cdr-rt identify` measures yours). A run file of two lines runs it, holding the pose
# the robot stands in (no `case`: then `cdr-rt move` / `cdr-rt follow` command it):
#   robot: my-arm.yaml
#   controller: pid_nftsm_generic.yaml      (a path relative to the run file, or your own copy)
name: my-arm
buses:
  can0: {interface: socketcan, channel: can0, bitrate: 1000000}   # sudo ip link set can0 up type can bitrate 1000000
  can1: {interface: socketcan, channel: can1, bitrate: 1000000}
joints:
  - name: base                  # CiA 402 drive (EPOS4, Elmo, ...) in cyclic synchronous torque
    bus: can0
    driver:
      protocol: cia402
      node_id: 1
      gear_ratio: 50.0          # motor turns per joint turn
      direction: 1              # -1 if positive torque turns the joint negative (`cdr-rt jog` tells)
      # position from the motor encoder 0x6064 (position_source: motor_encoder, the default); a drive with a
      # joint (load-side) encoder input: position_source: joint_encoder (0x60E4:1)
      cia402: {rated_torque: 0.5, counts_per_rev: 4096, rpdo_timeout_ms: 100}
    limits: {torque: 20.0, position_min_deg: -170, position_max_deg: 170, velocity_deg_s: 180,
             tracking_error_deg: 10}
  - name: shoulder
    bus: can0
    driver:
      protocol: cia402
      node_id: 2
      gear_ratio: 50.0
      cia402: {rated_torque: 0.5, counts_per_rev: 4096, rpdo_timeout_ms: 100}
    limits: {torque: 20.0, position_min_deg: -90, position_max_deg: 90, velocity_deg_s: 180, tracking_error_deg: 10}
  - name: elbow                 # an MIT-mode motor (CubeMars AK80-9); set its firmware timeout with the vendor tool
    bus: can1
    driver:
      protocol: mit
      node_id: 1
      gear_ratio: 1.0
      mit: {p_max: 12.5, v_max: 50.0, t_max: 18.0, firmware_timeout: 0.05}
    limits: {torque: 15.0, position_min_deg: -120, position_max_deg: 120, velocity_deg_s: 360, tracking_error_deg: 10}
  - name: wrist                 # an ODrive axis (CANSimple 0.6); its watchdog is set with odrivetool
    bus: can1
    driver:
      protocol: odrive
      node_id: 3
      gear_ratio: 9.0
      odrive: {watchdog_timeout: 0.1}
    limits: {torque: 5.0, position_min_deg: -180, position_max_deg: 180, velocity_deg_s: 360, tracking_error_deg: 10}
