"""ATE / RPE helpers."""

import numpy as np
import pytest

from services.mapping.lio import ate, rpe
from services.mapping.lio.geometry import make_T, so3_exp


def _traj(n=20):
    return np.array([make_T(so3_exp([0, 0, 0.1 * i]), [i * 1.0, 0.5 * i, 2.0]) for i in range(n)])


def test_identical_is_zero_and_offset_is_measured():
    gt = _traj()
    assert ate(gt, gt).rmse_m == pytest.approx(0.0, abs=1e-12)
    est = gt.copy()
    est[:, :3, 3] += [0.3, 0.0, 0.4]  # constant 0.5 m offset
    e = ate(est, gt, align="none")
    assert e.rmse_m == pytest.approx(0.5) and e.max_m == pytest.approx(0.5)
    assert ate(est, gt, align="initial").rmse_m == pytest.approx(0.0, abs=1e-9)
    assert rpe(est, gt, 1).rmse_m == pytest.approx(0.0, abs=1e-9)


def test_drift_is_not_hidden_by_initial_alignment():
    gt = _traj()
    est = gt.copy()
    est[:, 0, 3] += 0.01 * np.arange(20)  # 1 cm per step drift along x
    e = ate(est, gt, align="initial")
    assert e.max_m == pytest.approx(0.19, abs=1e-9)
    r = rpe(est, gt, 1)
    assert r.rmse_m == pytest.approx(0.01, rel=0.05)
    with pytest.raises(ValueError):
        ate(est[:5], gt)
