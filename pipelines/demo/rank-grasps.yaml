# rank-grasps parameters of the demo pipeline (keys: `binpick rank-grasps x y -o z --print-params`).
gripper: suction_30mm_long   # the gripper simulate-pick uses
families: [instance, surface]  # valley needs a parallel jaw
strategy: score
