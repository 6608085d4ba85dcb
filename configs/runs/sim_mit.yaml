# The paper robot on mit drives, simulated in real time; the proposed controller, case 1.
robot: ../robots/paper_2dof_mit.yaml
controller: ../controllers/pid_nftsm_robot.yaml
case: ../cases/case1.yaml
loop:
  period: 0.001
  clock: realtime
safety:
  reaction: disable
  fallback: tde_pd
