# The default run across two processes over socketcand, as on a robot PC whose drives are on a
# bus of their own. Start the simulated robot first, then the daemon, each in its terminal:
#   cdr-sim serve configs/runs/socketcand.yaml      # the robot: a socketcand server on 127.0.0.1:29536
#   cdr-rt run configs/runs/socketcand.yaml         # the controller, connecting to it
robot: ../robots/paper_2dof_socketcand.yaml
controller: ../controllers/pid_nftsm_robot.yaml
case: ../cases/case1.yaml
loop:
  period: 0.001
  clock: realtime
  # The TPDOs cross the TCP hop after the server's SYNC: wake 0.4 periods after it and wait up to
  # 0.45 more (CiA 402 applies the command at the next SYNC however late it left: no cost in
  # delay). Measured (rt_validate --only socketcand --scale 0.1): with the defaults 0.25/0.3, RMS
  # after 1 s 0.062/0.076 deg and 2.0 k wait timeouts a minute; with these, 0.042/0.043 and 100.
  read_offset: 0.4
  read_wait: 0.45
safety:
  reaction: disable
  fallback: tde_pd
  # Across two processes and a TCP hop on a shared 2-vCPU machine, a frame is now and then
  # 5-15 ms late (either process not scheduled); 20 periods ride that out, a silent drive or a
  # dead server still stops the robot within 20 ms (plus the drives' own 100 ms deadline).
  feedback_timeout_cycles: 20
