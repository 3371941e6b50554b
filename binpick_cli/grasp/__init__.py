"""Grasp candidates for rank-grasps: gripper geometry, the scene they are checked against, the three
candidate families (instance scores, depth valleys, surface sampling), collision checks and scores.

The batched kernels (collision checks, seals, normals) run their independent iterations on every
core (numba's prange; each iteration writes its own outputs, so the results do not depend on the
thread count). numba's own order of threading layers tries TBB first, which warns on stderr where
an older TBB is installed (open3d's); OpenMP, then numba's work queue, are what these kernels use.
"""

import numba

numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]  # (a permutation of all three)
