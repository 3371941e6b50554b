# Robotiq 2F-140 adaptive gripper with its standard fingertip pads, in parallel-grip mode: the wide
# sibling of the 2F-85, for parts over 85 mm across (the tissue box of paper 001 is 100 mm wide lying
# flat). Figures are approximate, after Robotiq's public 2F-140 datasheet; finger and chassis sizes
# estimated from the public CAD model. The grasp frame is the one of binpick_cli/grasp/gripper.py:
# x = closing direction, z = approach, origin midway between the fingertips.
schema: binpick.gripper
schema_version: 1
name: robotiq_2f140
kind: parallel_jaw
unit: mm
description: Robotiq 2F-140 (140 mm stroke), standard fingertips, parallel grip
max_opening: 140       # datasheet stroke: 0 to 140 mm between the pads
min_opening: 0
finger:
  length: 50           # distal phalanx from the pad's tip to the knuckle (approx.)
  width: 27            # fingertip pad width (along y, approx.)
  thickness: 10        # pad + phalanx thickness along the closing direction (approx.)
palm:
  width: 150           # chassis and linkage across the closing direction at mid stroke (approx.)
  depth: 75            # coupling / chassis depth (approx.)
  height: 120          # coupling face to the knuckles (approx.)
max_force_n: 125       # datasheet grip force range 10 to 125 N
