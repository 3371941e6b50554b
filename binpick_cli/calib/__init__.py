"""Camera and hand-eye calibration: calibration boards and their detection (board.py), intrinsics
(intrinsics.py), AX=XB / AX=ZB solvers, joint refinement and the accuracy report (handeye.py),
and readers of the sample layouts calibrate-handeye accepts (importers.py). Pure numpy / OpenCV /
scipy; no file writing, no CLI."""
