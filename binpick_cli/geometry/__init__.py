"""Pure-numpy geometry: rigid transforms, rotations, camera projection. No IO, no heavy imports."""
