robot: ../robots/paper_2dof_ideal.yaml
controller: ../controllers/pid_nftsm.yaml
case: ../cases/case1.yaml
loop: {clock: lockstep}
