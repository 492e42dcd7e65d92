import numpy as np
import pytest

from dancempc.config import PaperConfig, ReferenceConfig
from dancempc.correctors.base import CorrectorInput
from dancempc.correctors.paper import PaperCorrector
from dancempc.reference import build_reference

DT = 0.02


def _corrector(k1=0.5):
    ref = build_reference(
        ReferenceConfig.model_validate({"routine": [{"step": "CCL", "duration_s": 6.0}]})
    )
    return PaperCorrector(PaperConfig(k1=k1), ref, DT), ref


def _inp(t, qh=(0.0, 0.0, 0.0), active=(False, False, False)):
    z = np.zeros(3)
    return CorrectorInput(t, z, z, np.array(qh), np.array(active))


def test_untouched_tracks_desired_exactly():
    """Without a human, the command integrates exactly to the desired path (eq. 14)."""
    corr, ref = _corrector()
    for k in range(300):
        out = corr.step(_inp(k * DT))
        np.testing.assert_allclose(out.pose_ref, ref.pose(k * DT), atol=1e-12)
    np.testing.assert_allclose(corr.integrated_pose, ref.pose(6.0), atol=1e-9)
    np.testing.assert_allclose(corr.offset, 0.0, atol=1e-15)


def test_blending_and_cumulative_offset():
    """Eq. (8) blends on active axes only; eq. (15) keeps the accumulated offset for ever."""
    k1 = 0.5
    corr, ref = _corrector(k1)
    qh = (0.05, 0.3, 0.0)
    offset = np.zeros(3)
    for k in range(300):
        t = k * DT
        active = (True, False, False) if 100 <= k < 150 else (False, False, False)
        out = corr.step(_inp(t, qh, active))
        qd = ref.mean_velocity(t, t + DT)
        expected = qd.copy()
        if active[0]:
            expected[0] = (1 - k1) * qd[0] + k1 * qh[0]
        np.testing.assert_allclose(out.cmd, expected, atol=1e-12)
        np.testing.assert_allclose(out.pose_ref, ref.pose(t) + offset, atol=1e-12)
        offset = offset + (expected - qd) * DT
    assert corr.offset[1] == 0.0
    assert corr.offset[0] == pytest.approx(offset[0], abs=1e-12)
    wp = corr.corrected_waypoints(4.0)
    later = ref.waypoint_times_s > 4.0
    np.testing.assert_allclose(wp[later], ref.waypoints[later] + corr.offset)
    np.testing.assert_allclose(wp[~later], ref.waypoints[~later])
