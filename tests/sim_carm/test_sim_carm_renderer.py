"""The C-arm renderer: geometry, robot position, contrast, noise vs dose, markers, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vistad.sim.carm import (
    CArm,
    CArmRenderer,
    RenderOptions,
    default_carm_for,
    default_fiducials_mm,
    dose_per_frame_ugy,
    phantom_isocentre_mm,
)
from vistad.sim.phantoms import get_phantom


def rng(k: int = 0) -> np.random.Generator:
    return np.random.default_rng(k)


def dark_centroid(img: np.ndarray, bg: np.ndarray) -> np.ndarray:
    w = np.clip(bg.astype(float) - img.astype(float), 0.0, None)
    v, u = np.indices(w.shape)
    return np.array([(w * u).sum() / w.sum(), (w * v).sum() / w.sum()])


def test_default_carm_geometry():
    ph = get_phantom("helix")
    P = default_carm_for(ph)
    c = phantom_isocentre_mm(ph)
    assert P.image_size == (1024, 1024)
    assert P.mm_per_px(c) == pytest.approx(0.2, rel=1e-6)       # 0.28 mm pitch / 1.4
    assert np.allclose(P.project(c), [511.5, 511.5])
    assert np.linalg.norm(P.source_position_mm - c) == pytest.approx(1000.0 / 1.4)
    # top-down: +x goes right, +y goes up in the image
    du = P.project(c + [10, 0, 0]) - P.project(c)
    dv = P.project(c + [0, 10, 0]) - P.project(c)
    assert du[0] > 45 and abs(du[1]) < 1e-9 and dv[1] < -45
    uv = P.project(ph.sample(1.0))
    assert uv.min() > 20 and uv.max() < 1004      # the whole helix is in the field
    small = default_carm_for(ph, (256, 256))
    assert np.allclose(small.project(c + [30, 5, 0]) * 4 + 1.5, P.project(c + [30, 5, 0]), atol=1e-6)
    assert CArm().mm_per_px_at_isocentre == pytest.approx(0.2)


def test_loop_projection_crosses_itself():
    ph = get_phantom("loop")
    uv = default_carm_for(ph).project(ph.sample(0.5))
    a, b = uv[:-1], uv[1:]
    crossings = []
    for i in range(len(a)):
        j = np.arange(i + 3, len(a))
        if not len(j):
            continue
        d1 = b[i] - a[i]
        d2 = b[j] - a[j]
        den = d1[0] * d2[:, 1] - d1[1] * d2[:, 0]
        ok = np.abs(den) > 1e-12
        r = a[j] - a[i]
        ti = (r[:, 0] * d2[:, 1] - r[:, 1] * d2[:, 0]) / np.where(ok, den, 1)
        tj = (r[:, 0] * d1[1] - r[:, 1] * d1[0]) / np.where(ok, den, 1)
        hit = ok & (ti >= 0) & (ti <= 1) & (tj >= 0) & (tj <= 1)
        crossings += [(i, int(k)) for k in j[hit]]
    assert len(crossings) >= 1
    i, k = crossings[0]
    s_gap = (k - i) * 0.5
    depth_gap = abs(ph.sample(0.5)[i][2] - ph.sample(0.5)[k][2])
    assert s_gap > 20 and depth_gap > 5           # far apart along the vessel and in depth


@pytest.mark.parametrize("name", ["helix", "loop", "s_bend"])
def test_robot_blob_centroid_matches_truth_pixel(name):
    ph = get_phantom(name)
    r = CArmRenderer(default_carm_for(ph), ph, RenderOptions(noise=False))
    bg, truth0 = r.render(None, 0.0, rng())
    assert truth0["visible"] is False and truth0["pixel"] is None
    for s in np.linspace(4.0, ph.length_mm - 4.0, 7):
        img, truth = r.render(float(s), 0.0, rng())
        assert truth["visible"]
        c = dark_centroid(img, bg)
        assert np.hypot(*(c - truth["pixel"])) < 1.0
        assert np.allclose(truth["position_mm"], ph.point_at(s), atol=1e-3)
        u0, v0, u1, v1 = truth["bbox_px"]
        assert u0 <= truth["pixel"][0] <= u1 and v0 <= truth["pixel"][1] <= v1
        # 5 mm at ~0.2 mm/px, foreshortened by the tangent's tilt out of the image plane
        expected = np.linalg.norm(r.projection.jacobian(ph.point_at(s)) @ ph.tangent_at(s)) * 5.0
        assert truth["length_px"] == pytest.approx(expected, rel=0.02)


def test_robot_contrast_and_size():
    ph = get_phantom("straight")
    r = CArmRenderer(default_carm_for(ph), ph, RenderOptions(noise=False))
    bg, _ = r.render(None, 0.0, rng())
    img, truth = r.render(50.0, 0.0, rng())
    u, v = (int(round(x)) for x in truth["pixel"])
    contrast = 1.0 - img[v, u] / bg[v, u]
    assert 0.5 < contrast < 0.62                         # C = 0.6 through the centre, a little PSF loss
    u0, v0, u1, v1 = truth["bbox_px"]
    assert 7 <= v1 - v0 + 1 <= 11                        # 1.8 mm ~ 9 px wide
    assert 24 <= u1 - u0 + 1 <= 34                       # 5 mm ~ 25 px plus the rounded caps' blur
    assert truth["angle_deg"] == pytest.approx(0.0, abs=1e-6)


def test_lumen_is_nearly_invisible():
    ph = get_phantom("straight")
    P = default_carm_for(ph)
    with_lumen = CArmRenderer(P, ph, RenderOptions(noise=False, background_strength=0.0, gradient=0.0))
    img, _ = with_lumen.render(None, 0.0, rng())
    on = float(img[511, 300:700].mean())
    off = float(img[470, 300:700].mean())
    assert 0.0 < 1.0 - on / off < 0.05


def noise_variance(dose_ugy: float, electronic: float = 0.0) -> float:
    ph = get_phantom("straight")
    P = default_carm_for(ph, (256, 256))
    kw = dict(background_strength=0.0, gradient=0.0, lumen_contrast=0.0, electronic_noise_quanta=electronic, dose_ugy_per_frame=dose_ugy)
    clean, _ = CArmRenderer(P, ph, RenderOptions(noise=False, **kw)).render(None, 0.0, rng())
    r = CArmRenderer(P, ph, RenderOptions(**kw))
    diffs = [r.render(None, 0.0, rng(k))[0].astype(float) - clean for k in range(8)]
    return float(np.var(np.stack(diffs)[:, 20:-20, 20:-20]))


def test_noise_variance_scales_inversely_with_dose():
    v1 = noise_variance(0.78)
    v4 = noise_variance(4 * 0.78)
    assert v1 / v4 == pytest.approx(4.0, rel=0.1)
    # absolute level: Poisson with N = q0 K_det A_px DQE quanta, PSF-blurred (sum k^2 ~ 1/(4 pi sigma^2))
    ph = get_phantom("straight")
    r = CArmRenderer(default_carm_for(ph, (256, 256)), ph, RenderOptions(electronic_noise_quanta=0.0))
    T = float(np.exp(-RenderOptions().background_offset))
    expected = (235.0 * T) ** 2 / (T * r.quanta_per_px) / (4 * np.pi * 0.7**2)
    assert v1 == pytest.approx(expected, rel=0.35)
    assert noise_variance(0.78, electronic=3.0) > v1


def test_quanta_per_pixel_follow_physics_sheet():
    ph = get_phantom("straight")
    r = CArmRenderer(default_carm_for(ph), ph, RenderOptions(noise=False))
    # 0.78 uGy reference -> 30 nGy at the detector; 0.28 mm pixel; DQE 0.6
    assert r.quanta_per_px == pytest.approx(30174 * 0.030 * 0.28**2 * 0.6, rel=1e-3)


def test_fiducials_are_visible_dark_spots():
    ph = get_phantom("helix")
    P = default_carm_for(ph)
    F = default_fiducials_mm(ph)
    r = CArmRenderer(P, ph, RenderOptions(fiducials_mm=tuple(map(tuple, F))))
    img, _ = r.render(None, 0.0, rng(1))
    smooth = cv2.GaussianBlur(img, (0, 0), 1.5)
    mask = (smooth < 0.45 * cv2.GaussianBlur(img, (0, 0), 25)).astype(np.uint8)
    n, _, stats, cents = cv2.connectedComponentsWithStats(mask)
    spots = cents[1:][stats[1:, cv2.CC_STAT_AREA] > 10]
    assert len(spots) == len(F) == 8
    truth = P.project(F)
    for t in truth:
        assert np.min(np.linalg.norm(spots - t, axis=1)) < 1.0
    assert np.allclose(r.fiducials_px, truth)


def test_frames_are_deterministic_by_seed():
    ph = get_phantom("helix")
    P = default_carm_for(ph, (256, 256))
    a = CArmRenderer(P, ph, RenderOptions(seed=3, flicker=0.05))
    b = CArmRenderer(P, ph, RenderOptions(seed=3, flicker=0.05))
    c = CArmRenderer(P, ph, RenderOptions(seed=4, flicker=0.05))
    ia, ta = a.render(100.0, 1.0, rng(7))
    ib, tb = b.render(100.0, 1.0, rng(7))
    assert np.array_equal(ia, ib) and ta == tb
    assert not np.array_equal(ia, a.render(100.0, 1.0, rng(8))[0])     # another frame's noise
    assert np.abs(ia.astype(int) - c.render(100.0, 1.0, rng(7))[0]).mean() > 3  # another scene


def test_distractors_in_truth_and_image():
    ph = get_phantom("helix")
    P = default_carm_for(ph)
    r = CArmRenderer(P, ph, RenderOptions(wire=True, blob_distractor=True, noise=False, seed=2))
    ts = np.arange(0.0, 14.0, 0.25)
    on = [t for t in ts if r.blob_visible(t)]
    assert 0 < len(on) < len(ts)                         # present for some frames only
    bg_off = None
    for t in ts:
        if not r.blob_visible(t):
            bg_off, _ = r.render(None, t, rng())
            break
    img, truth = r.render(None, on[0], rng())
    kinds = [d["kind"] for d in truth["distractors"]]
    assert kinds == ["wire", "blob"]
    u, v = (int(round(x)) for x in truth["distractors"][1]["pixel"])
    assert img[v, u] < 0.6 * bg_off[v, u]                # a robot-like dark object
    assert np.linalg.norm(r.wire_px[-1] - r.wire_px[0]) > 300   # a long wire


def test_slow_gradient_and_flicker_change_exposure():
    ph = get_phantom("straight")
    P = default_carm_for(ph, (128, 128))
    r = CArmRenderer(P, ph, RenderOptions(noise=False, flicker=0.1, slow_gradient=0.2))
    means = [float(r.render(None, t, rng(k))[0].mean()) for k, t in enumerate(np.linspace(0, 20, 8))]
    assert np.std(means) > 2.0


def test_dose_per_frame_matches_physics_sheet():
    assert dose_per_frame_ugy(15) == pytest.approx(0.78)
    assert dose_per_frame_ugy(30) == pytest.approx(0.656, abs=0.002)
    assert dose_per_frame_ugy(7.5) == pytest.approx(0.928, abs=0.002)
    assert dose_per_frame_ugy(3.75) == pytest.approx(1.103, abs=0.002)
    # 0.70 mGy/min at 15 pps
    assert dose_per_frame_ugy(15) * 15 * 60 / 1000 == pytest.approx(0.70, abs=0.005)


def test_one_pass_display_conversion_equals_the_two_pass_one():
    """The renderer's 8-bit conversion at gain 1 (one saturating add) gives exactly what
    max(out, 0) + convertScaleAbs give: rounding to nearest (halves to even), clipping both ends."""
    from vistad.sim.carm import _to_display

    r = rng(5)
    x = r.normal(60.0, 90.0, (300, 301)).astype(np.float32)
    edge = [-1e10, -300.0, -0.5, -0.49999997, -0.0, 0.0, 0.49999997, 0.5, 1.5, 2.5, 3.4999998, 127.5, 128.5,
            254.5, 254.50002, 255.0, 255.5, 300.0, 1e10, np.inf, -np.inf]
    x[0, : len(edge)] = edge
    ref = cv2.convertScaleAbs(cv2.max(x.copy(), 0.0))
    assert np.array_equal(_to_display(x.copy(), 1.0), ref)
    assert np.array_equal(_to_display(x.copy(), 0.8), cv2.convertScaleAbs(cv2.max(x.copy(), 0.0), alpha=0.8))


def test_a_scene_is_built_once_per_process_and_renders_the_same():
    """Renderers of one scene share its static arrays (read-only), and frames are the same as
    from a freshly built scene; another seed is another scene."""
    from vistad.sim import carm

    ph = get_phantom("helix")
    P = default_carm_for(ph, (256, 256))
    opts = RenderOptions(seed=11, fiducials_mm=tuple(map(tuple, default_fiducials_mm(ph))), wire=True, blob_distractor=True)
    a = CArmRenderer(P, ph, opts)
    b = CArmRenderer(P, ph, opts)
    assert b._base is a._base and b._bank[0] is a._bank[0] and not a._base.flags.writeable
    carm._SCENES.clear()
    fresh = CArmRenderer(P, ph, opts)
    assert fresh._base is not a._base
    for t in (0.0, 0.5, 3.0):   # with and without the blob distractor
        ia, ta = a.render(40.0 + t, t, rng(3))
        ia2, _ = a.render(40.0 + t, t, rng(3))                         # the ray windows now cached
        ib, tb = fresh.render(40.0 + t, t, rng(3))
        assert np.array_equal(ia, ib) and np.array_equal(ia, ia2) and ta == tb
    other = CArmRenderer(P, ph, RenderOptions(seed=12))
    assert other._base is not a._base


def _reference_chord(o, d, A, B, r):
    """The capsule chord as first written (3-vector matrix products): the reference of the fast one."""
    L = float(np.linalg.norm(B - A))
    a = (B - A) / L
    w = o - A
    da = d @ a
    wa = float(w @ a)
    dperp = d - da[..., None] * a
    wperp = w - wa * a
    qa = np.einsum("...k,...k->...", dperp, dperp)
    qb = 2.0 * (dperp @ wperp)
    qc = float(wperp @ wperp) - r * r
    disc = qb * qb - 4.0 * qa * qc
    enter = np.full(d.shape[:-1], np.inf)
    exit_ = np.full(d.shape[:-1], -np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (disc > 0) & (qa > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        l1, l2 = (-qb - sq) / (2.0 * qa), (-qb + sq) / (2.0 * qa)
        s1, s2 = (0.0 - wa) / da, (L - wa) / da
        lo = np.where(np.abs(da) > 1e-12, np.minimum(s1, s2), -np.inf)
        hi = np.where(np.abs(da) > 1e-12, np.maximum(s1, s2), np.inf)
        c_lo, c_hi = np.maximum(l1, lo), np.minimum(l2, hi)
        hit = ok & (c_hi > c_lo)
        enter, exit_ = np.where(hit, c_lo, enter), np.where(hit, c_hi, exit_)
    for c in (A, B):
        wc = o - c
        b = d @ wc
        disc_s = b * b - (float(wc @ wc) - r * r)
        hit = disc_s > 0
        sq = np.sqrt(np.where(hit, disc_s, 0.0))
        enter = np.where(hit, np.minimum(enter, -b - sq), enter)
        exit_ = np.where(hit, np.maximum(exit_, -b + sq), exit_)
    return np.maximum(0.0, np.where(np.isfinite(enter), exit_ - enter, 0.0))


@pytest.mark.parametrize("name", ["helix", "sinusoid", "loop"])
def test_fast_capsule_rays_and_chord_match_the_reference(name):
    """The cached ray tiles equal a fresh trace exactly; the capsule chord agrees with the 3-vector
    reference to rounding; no ray outside the traced inner block meets the capsule."""
    from vistad.sim.carm import _capsule_chord

    ph = get_phantom(name)
    r = CArmRenderer(default_carm_for(ph), ph, RenderOptions(noise=False, lumen_contrast=0.0))
    rad = 0.5 * r.options.robot_diameter_mm
    hits = 0
    for s in np.linspace(0.5, ph.length_mm - 0.5, 40):
        c, tau = ph.point_at(s), ph.tangent_at(s)
        A, B = c - 2.5 * tau, c + 2.5 * tau
        (u0, v0, u1, v1), inner = r._capsule_window(A, B, rad)
        o, d = r._trace_rays(u0, v0, u1, v1, 2)
        dx, dy, dz = r._ray_block(u0, v0, u1, v1, 2)
        assert np.array_equal(np.stack([dx, dy, dz], axis=-1), d)
        ref = _reference_chord(o, d, A, B, rad)
        assert np.allclose(_capsule_chord(o, dx, dy, dz, A, B, rad), ref, rtol=0.0, atol=1e-6)
        iu0, iv0, iu1, iv1 = inner
        outside = np.ones(ref.shape, bool)
        outside[(iv0 - v0) * 2 : (iv1 - v0 + 1) * 2, (iu0 - u0) * 2 : (iu1 - u0 + 1) * 2] = False
        assert not ref[outside].any()
        hits += int((ref > 0).sum())
    assert hits > 1000 and 2 * rad * 0.9 < ref.max() < 5.0 + 2 * rad   # through the body, at most along it


def test_direct_8bit_frames_equal_the_float_path():
    """At gain 1 the frame goes to 8 bits in the pass that adds the static signal and the capsule
    windows are converted on their own: bit-identical to building the whole float frame first."""
    from vistad.sim.carm import _to_display

    ph = get_phantom("helix")
    P = default_carm_for(ph, (256, 256))
    r = CArmRenderer(P, ph, RenderOptions(seed=2, fiducials_mm=tuple(map(tuple, default_fiducials_mm(ph))), wire=True, blob_distractor=True))
    period, on = r.options.blob_period_s, r.options.blob_on_s
    t_blob = (-r.blob_phase_s) % period + 0.5 * on
    for k, (s, t) in enumerate([(40.0, 0.0), (41.3, t_blob), (None, t_blob), (0.0, 0.2), (ph.length_mm, t_blob + 0.1)]):
        got, truth = r.render(s, t, rng(k))
        g = rng(k)
        field_ = r._bank[int(g.integers(len(r._bank)))]
        oy, ox = (int(x) for x in g.integers(0, r.options.noise_pad_px + 1, size=2))
        noise = field_[oy : oy + r.height, ox : ox + r.width]
        sign = 1.0 if g.random() < 0.5 else -1.0
        out = cv2.add(cv2.multiply(r._sd, noise, scale=sign), r._base)
        caps = []
        if s is not None:
            caps.append((ph.point_at(s), ph.tangent_at(s)))
        if r.blob_visible(t):
            caps.append((r.blob_centre_mm, r.blob_axis))
        r._paste_capsules(out, noise, sign, caps)
        assert np.array_equal(got, _to_display(out, 1.0)), k
    assert len(caps) == 2 and truth["bbox_px"] is not None
