"""bench-handeye's Cramér-Rao bound (benchmarks/bench_handeye.py): the error it predicts is the error
the ML estimator for the same pose-noise model makes over repeated noise draws of one data set."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from binpick_cli.calib import synthetic as S

BENCH = Path(__file__).resolve().parents[1] / "benchmarks" / "bench_handeye.py"


@pytest.fixture(scope="module")
def bench():
    spec = importlib.util.spec_from_file_location("bench_handeye", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("setup", S.SETUPS)
def test_bound_predicts_the_ml_estimators_error(bench, setup):
    rot_deg, trans_m = 0.1, 0.0005
    d = S.synthetic_pairs(setup, 20, np.random.default_rng(7000), rot_deg, trans_m, 0.0)
    X, Y, F, C = d["T_handeye"], d["T_other"], d["T_base_from_flange"], d["T_cam_from_target"]
    r_b, t_b = bench.crlb_errors(setup, X, Y, F, C, rot_deg, trans_m, rot_deg, trans_m, np.random.default_rng(1),
                                 draws=4000)
    rng = np.random.default_rng(5)
    r_ml, t_ml = [], []
    for _ in range(40):
        Fn = np.array([S.perturb(f, rng, rot_deg, trans_m) for f in F])
        Cn = np.array([S.perturb(c, rng, rot_deg, trans_m) for c in C])
        Xh, _ = bench.ref_pose_ml(setup, X, Y, Fn, Cn, rot_deg, trans_m, rot_deg, trans_m)
        r_ml.append(bench.rot_err_deg(Xh, X))
        t_ml.append(bench.trans_err_m(Xh, X))
    # medians of 40 draws scatter by about 15 %; a bound off by a factor (a wrong covariance or
    # Jacobian) is far outside
    assert np.median(r_ml) == pytest.approx(np.median(r_b), rel=0.3)
    assert np.median(t_ml) == pytest.approx(np.median(t_b), rel=0.3)
    # twice the noise, twice the bound
    r2, t2 = bench.crlb_errors(setup, X, Y, F, C, 2 * rot_deg, 2 * trans_m, 2 * rot_deg, 2 * trans_m,
                               np.random.default_rng(1), draws=4000)
    np.testing.assert_allclose([np.median(r2), np.median(t2)], [2 * np.median(r_b), 2 * np.median(t_b)], rtol=1e-6)


@pytest.mark.parametrize("setup", S.SETUPS)
def test_corner_bound_scales_with_the_noise_and_falls_with_more_poses(bench, setup):
    d = S.synthetic_pairs(setup, 20, np.random.default_rng(9000), 0.1, 0.0005, 0.3, board_rot_noise_deg=0.0,
                          board_trans_noise_m=0.0)
    X, Y, F, K, obj = d["T_handeye"], d["T_other"], d["T_base_from_flange"], d["K"], d["object_points"]

    def medians(F_, rot_deg, trans_m, px):
        r, t = bench.crlb_corner_errors(setup, X, Y, F_, K, obj, rot_deg, trans_m, px, np.random.default_rng(1),
                                        draws=4000)
        return np.array([np.median(r), np.median(t)])

    base = medians(F, 0.1, 0.0005, 0.3)
    np.testing.assert_allclose(medians(F, 0.2, 0.001, 0.6), 2 * base, rtol=1e-5)
    assert np.all(medians(F[:10], 0.1, 0.0005, 0.3) > base)  # half the poses: less information
