"""pybullet world, robot, grippers and pick execution for simulate-pick."""
