# The suction_30mm cup on a 250 mm extension tube: what a bin-picking cell mounts so that the robot's
# wrist stays above the rim while the cup reaches the floor of a 150 mm deep bin (with the 100 mm tube
# of suction_30mm a Panda's wrist hits the walls for parts within ~6 cm of them). Catalogue values, rounded.
schema: binpick.gripper
schema_version: 1
name: suction_30mm_long
kind: suction
unit: mm
description: 30 mm bellows suction cup on a 20 mm x 250 mm extension tube (reaches into 150 mm deep bins)
cup:
  diameter: 30         # lip diameter
  height: 20           # lip to the cup's fitting, uncompressed
body:
  diameter: 20         # tube / vacuum generator housing behind the cup
  length: 250          # an extension long enough that the wrist stays above the rim of a 150 mm deep bin
max_tilt_deg: 20       # bellows cups follow surfaces tilted up to ~20 deg off the approach
seal_tolerance: 2      # the lip seals on a patch that deviates from a plane by <= ~2 mm
max_force_n: 20        # theoretical hold at -60 kPa: pi (15 mm)^2 x 60 kPa = 42 N; about half, for safety
