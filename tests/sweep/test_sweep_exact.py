"""The speed rewrites of issue #18 give the values of the code they replace, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.plugins.detectors import blob


@pytest.mark.parametrize("seed", range(40))
def test_blob_integer_medians_equal_numpy(seed):
    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(3, 90)), int(rng.integers(3, 90))
    spread = int(rng.choice([1, 3, 20, 255]))
    bg = np.clip(rng.integers(0, 256) + rng.integers(-spread, spread + 1, (h, w)), 0, 255).astype(np.uint8)
    sm = np.clip(bg.astype(int) + rng.integers(-spread, spread + 1, (h, w)), 0, 255).astype(np.uint8)
    # the blob detector's noise estimate, the numpy way
    d = (sm.astype(np.int16) - bg).ravel()
    gy, gx = np.gradient(bg.astype(np.float32))
    g = (np.abs(gx) + np.abs(gy)).ravel()
    g2 = blob._gradient_l1_x2(bg).ravel()
    assert np.array_equal(g2, 2 * g)
    sel = d[g <= np.median(g)]
    assert np.array_equal(sel, d[g2 <= blob._median_small_int(g2, 0, 1020)])
    med = float(np.median(sel))
    assert blob._median_small_int(sel, -255, 255) == med
    dev2 = np.abs(2 * sel.astype(np.int32) - int(2 * med))
    assert 0.5 * blob._median_small_int(dev2, 0, 1020) == float(np.median(np.abs(sel - med)))
    assert blob._median_small_int(bg, 0, 255) == float(np.median(bg))
    for n in (1, 2, 3, 4):   # odd and even counts, repeated values
        a = rng.integers(-255, 256, n).astype(np.int16)
        assert blob._median_small_int(a, -255, 255) == float(np.median(a))


def test_ik_svd_is_numpys():
    from vistad.io import kinematics

    rng = np.random.default_rng(7)
    for _ in range(50):
        J = rng.standard_normal((6, 7)) * rng.choice([1e-3, 1.0, 300.0])
        J[:, int(rng.integers(7))] *= rng.choice([0.0, 1.0])   # a pinned joint's zero column
        for a, b in zip(kinematics._svd(J), np.linalg.svd(J)):
            assert a.dtype == b.dtype and a.shape == b.shape and np.array_equal(a, b)


def test_ik_step_box_fast_path_equals_the_loop():
    """_box_step's first pass without the active-set bookkeeping: the same step as the loop."""
    from vistad.io import kinematics as k

    def loop_version(J, e, q, dq0, lo, hi, lam):
        active = np.zeros(k.N_JOINTS, dtype=bool)
        fixed = np.zeros(k.N_JOINTS)
        for _ in range(4):
            if active.any():
                free = ~active
                Ja, ea, d0 = J * free, e - J[:, active] @ fixed[active], None if dq0 is None else dq0 * free
            else:
                Ja, ea, d0 = J, e, dq0
            dq = k._dls(Ja, ea, lam, d0)
            dq[active] = fixed[active]
            qn = q + dq
            over = ((qn < lo) | (qn > hi)) & ~active
            if not over.any():
                break
            fixed[over] = np.clip(qn[over], lo[over], hi[over]) - q[over]
            active |= over
        return np.clip(q + dq, lo, hi) - q

    rng = np.random.default_rng(3)
    for i in range(300):
        J = rng.standard_normal((6, 7)) * 100.0
        e = rng.standard_normal(6) * rng.choice([0.01, 1.0, 10.0])
        q = rng.uniform(-1.0, 1.0, 7)
        box = rng.choice([1e-4, 1e-2, 1.0])
        lo, hi = q - box, q + box
        dq0 = None if i % 2 else rng.standard_normal(7) * 1e-3
        assert np.array_equal(k._box_step(J, e, q, dq0, lo, hi, k.DAMPING_MAX), loop_version(J, e, q, dq0, lo, hi, k.DAMPING_MAX))


def test_emulator_pose_elements_from_fk_f_equal_fk():
    from vistad.io import kinematics
    from vistad.sim import robot

    rng = np.random.default_rng(11)
    for _ in range(200):
        q = tuple(rng.uniform(-2.5, 2.5, 7).tolist())
        (r00, r01, r02, tx), (r10, r11, r12, ty), (r20, r21, r22, tz), _ = kinematics.fk(q).tolist()
        assert robot._pose_elements(q) == (tx, ty, tz, *robot._quat_wxyz(r00, r01, r02, r10, r11, r12, r20, r21, r22))
