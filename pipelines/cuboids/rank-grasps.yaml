# rank-grasps parameters of the cuboids pipeline (keys: `binpick rank-grasps x y -o z --print-params`).
gripper: robotiq_2f140   # the gripper simulate-pick uses; it opens to 140 mm, the tissue box is 100 mm wide
strategy: score
