"""The yolo full-ROI search (no fresh hint: start-up, after a loss) is two-stage (issue 11).

The ROI at ``search_scale`` proposes; native-scale ``crop_px`` windows around the ``confirm``
best proposals decide. What these tests hold it to: the result is the native window's box (as
accurate as a one-pass native search), a proposal the window does not confirm is never returned
(a miss, not a made-up detection), proposals beyond ``confirm`` are dropped, the exposure
retry carries over to the window, the plan falls back to one pass where two stages are not less
work, and bad option values are one clear error line. The failure modes use a scripted engine
(the network's rows per input shape) so that each branch is forced, not hoped for.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="the yolo plugin's default backend needs onnxruntime")

from vistad.bus import Bus
from vistad.cli import main
from vistad.clock import ManualClock
from vistad.plugins.detectors.yolo import YoloDetector, _flatten
from vistad.protocols import PluginContext
from vistad.sim.dataset import carm_view, heldout_phantom, render_sequence
from vistad.sim.xray_variants import twin_from_phantom
from vistad.types import SearchHint

REPO = Path(__file__).resolve().parents[2]
EXAMPLE = REPO / "etc" / "examples" / "yolo.toml"
WIDE_ROI = (0.0, 0.0, 1024.0, 600.0)  # 1024 x 600 px: one pass would be at 0.625, two stages at 0.5


def _ctx(roi=None, band: bool = False) -> PluginContext:
    if not band:
        return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, roi_px=roi)
    ph = heldout_phantom()
    proj, _ = carm_view(ph, None, 1024)
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=twin_from_phantom(ph), projection=proj, roi_px=roi)


class ScriptedEngine:
    """Stands in for the network: rows (cx, cy, w, h, score in network px) per call, chosen by
    whether the input is the confirmation window (``crop_px`` square) or the coarse pass; every
    call is recorded (shape, a copy of the patch)."""

    def __init__(self, coarse: list[list[list[float]]], window: list[list[list[float]]], side: int = 160) -> None:
        self.coarse, self.window, self.side = list(coarse), list(window), side
        self.calls: list[tuple[str, tuple[int, int], np.ndarray]] = []

    def settings(self) -> dict:
        return {"backend": "scripted", "threads": 1, "spinning": False}

    def infer(self, patch: np.ndarray, shape: tuple[int, int], conf: float) -> np.ndarray:
        kind = "window" if shape == (self.side, self.side) else "coarse"
        self.calls.append((kind, shape, patch.copy()))
        script = self.window if kind == "window" else self.coarse
        rows = script.pop(0) if script else []
        rows = [r for r in rows if r[4] > conf]
        return np.asarray(rows, np.float32).reshape(-1, 5)


def _scripted(coarse, window, **opts) -> tuple[YoloDetector, ScriptedEngine]:
    det = YoloDetector(YoloDetector.Options(warmup=False, **opts), _ctx(WIDE_ROI))
    eng = ScriptedEngine(coarse, window, det.options.crop_px)
    det._engine = eng  # noqa: SLF001 - the network is the one thing replaced
    return det, eng


def _scene() -> np.ndarray:
    rng = np.random.default_rng(5)
    return rng.integers(90, 170, (1024, 1024), dtype=np.uint8)


# -- the plan -------------------------------------------------------------------------------------

def test_plan_two_stage_only_where_it_is_less_work():
    band = YoloDetector(YoloDetector.Options(warmup=False), _ctx(band=True))
    roi = band._roi_box(1024, 1024)  # noqa: SLF001 - the band's box of the held-out scene (609 x 250 px)
    assert band._full_plan(roi) == (0.5, True)  # noqa: SLF001
    one = YoloDetector(YoloDetector.Options(warmup=False, search_scale=1.0), _ctx(band=True))
    assert one._full_plan(roi) == (1.0, False)  # noqa: SLF001 - the former single native pass
    # a small ROI: half scale + one window would be as much input as the native ROI itself
    small = YoloDetector(YoloDetector.Options(warmup=False), _ctx((100.0, 100.0, 300.0, 300.0)))
    assert small._full_plan(small._roi_box(1024, 1024)) == (1.0, False)  # noqa: SLF001
    # no confirmation: the smaller search size alone
    coarse = YoloDetector(YoloDetector.Options(warmup=False, confirm=0), _ctx(band=True))
    assert coarse._full_plan(roi) == (0.5, False)  # noqa: SLF001


def test_warmup_runs_the_confirmation_window_shape():
    det = YoloDetector(YoloDetector.Options(use_hint=False), _ctx(band=True))
    assert (det.options.crop_px, det.options.crop_px) in det._engine._buffers  # noqa: SLF001
    assert det.stats["confirm_searches"] == 0  # warm-up counts nothing


# -- on the shipped model -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def heldout_frames() -> list:
    return list(render_sequence(0.0, 2)) + list(render_sequence(75.0, 2))


def test_two_stage_finds_the_robot_at_native_accuracy(heldout_frames):
    two = YoloDetector(YoloDetector.Options(), _ctx(band=True))
    one = YoloDetector(YoloDetector.Options(warmup=False, search_scale=1.0), _ctx(band=True))
    for fr in heldout_frames:
        a, b = two.detect(fr.image, None), one.detect(fr.image, None)
        assert a, fr.tilt_deg
        assert math.hypot(a[0].u_px - fr.pixel[0], a[0].v_px - fr.pixel[1]) < 1.5
        # the returned box is the native window's: it agrees with the one-pass native search
        assert math.hypot(a[0].u_px - b[0].u_px, a[0].v_px - b[0].v_px) < 1.0
    assert two.stats["full_searches"] == len(heldout_frames)
    assert two.stats["confirm_searches"] >= len(heldout_frames)


def test_robot_painted_out_gives_no_detection_there(heldout_frames):
    fr = heldout_frames[0]
    det = YoloDetector(YoloDetector.Options(warmup=False), _ctx(band=True))
    blank = fr.image.copy()
    u, v = (int(round(x)) for x in fr.pixel)
    blank[v - 20 : v + 21, u - 20 : u + 21] = fr.image[v - 20 : v + 21, u + 60 : u + 101]
    out = det.detect(blank, None)
    assert all(math.hypot(c.u_px - u, c.v_px - v) > 6 for c in out)
    assert all(c.confidence < 0.5 for c in out)


# -- failure modes, forced with the scripted network ----------------------------------------------

def test_a_proposal_the_native_window_does_not_confirm_is_a_miss():
    # the coarse pass (scale 0.5) proposes a robot at network (100, 50) -> image (199.5, 99.5);
    # the native window around it finds nothing: nothing is returned
    det, eng = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[]])
    assert det.detect(_scene(), None) == []
    kinds = [k for k, _, _ in eng.calls]
    assert kinds == ["coarse", "window"], kinds  # no flattened retry of a window the raw pass proposed
    assert det.stats["unconfirmed"] == 1 and det.stats["confirm_searches"] == 1 and det.stats["detections"] == 0


def test_the_confirmed_box_is_the_native_windows_box():
    img = _scene()
    det, eng = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[[83.0, 79.0, 24.0, 10.0, 0.7]]])
    out = det.detect(img, None)
    assert len(out) == 1
    # the window: 160 px centred on (199.5, 99.5), shifted inside the ROI -> origin (120, 20)
    assert out[0].u_px == pytest.approx(120 + 83.0 - 0.5) and out[0].v_px == pytest.approx(20 + 79.0 - 0.5)
    assert out[0].confidence == pytest.approx(0.7) and out[0].length_px == pytest.approx(24.0)
    assert np.array_equal(eng.calls[1][2], img[20:180, 120:280])  # the raw native pixels
    # a window box beyond the proposal's gate (margin + half its size) is not the proposal's robot
    det, _ = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[[150.0, 150.0, 24.0, 10.0, 0.9]]])
    assert det.detect(img, None) == []


def test_proposals_beyond_confirm_are_dropped_not_returned():
    coarse = [[[100.0, 50.0, 12.0, 5.0, 0.9], [300.0, 150.0, 12.0, 5.0, 0.8], [400.0, 60.0, 12.0, 5.0, 0.7]]]
    det, eng = _scripted(coarse=coarse, window=[[[80.0, 80.0, 24.0, 10.0, 0.6]]], confirm=1)
    out = det.detect(_scene(), None)
    assert len(out) == 1 and [k for k, _, _ in eng.calls].count("window") == 1
    assert det.stats["unconfirmed"] == 2
    # with confirm = 2 the second proposal gets its window, the third is still dropped
    det, eng = _scripted(coarse=coarse, window=[[[80.0, 80.0, 24.0, 10.0, 0.6]], [[80.0, 80.0, 24.0, 10.0, 0.5]]], confirm=2)
    out = det.detect(_scene(), None)
    assert [round(d.confidence, 2) for d in out] == [0.6, 0.5]
    assert all(abs(d.u_px - 800.0) > 100 for d in out)  # nothing from the third proposal (image u ~800)


def test_a_proposal_far_weaker_than_the_best_gets_no_window():
    # window scores are not comparable across windows (each its own context): a proposal under
    # confirm_ratio of the best first-pass score is dropped, not confirmed into a rival
    coarse = [[[100.0, 50.0, 12.0, 5.0, 0.4], [300.0, 150.0, 12.0, 5.0, 0.15]]]
    window = [[[80.0, 80.0, 24.0, 10.0, 0.45]], [[80.0, 80.0, 8.0, 8.0, 0.55]]]
    det, eng = _scripted(coarse=[list(coarse[0])], window=[list(w) for w in window])
    out = det.detect(_scene(), None)
    assert len(out) == 1 and out[0].confidence == pytest.approx(0.45) and det.stats["unconfirmed"] == 1
    assert [k for k, _, _ in eng.calls].count("window") == 1
    det, eng = _scripted(coarse=[list(coarse[0])], window=[list(w) for w in window], confirm_ratio=0.0)
    out = det.detect(_scene(), None)
    assert [round(d.confidence, 2) for d in out] == [0.55, 0.45]  # both windows; most confident first


def test_two_proposals_of_one_robot_give_one_box():
    # a long robot proposed twice (both ends): the second proposal lies on the first's native box
    coarse = [[[100.0, 50.0, 12.0, 5.0, 0.9], [104.0, 50.0, 12.0, 5.0, 0.8]]]
    det, eng = _scripted(coarse=coarse, window=[[[80.0, 80.0, 30.0, 10.0, 0.7]]])
    out = det.detect(_scene(), None)
    assert len(out) == 1 and [k for k, _, _ in eng.calls].count("window") == 1


def test_nothing_anywhere_is_a_miss_after_the_flattened_retry_with_no_window():
    det, eng = _scripted(coarse=[[], []], window=[])
    assert det.detect(_scene(), None) == []
    assert [k for k, _, _ in eng.calls] == ["coarse", "coarse"]  # raw, then exposure-flattened
    assert det.stats["flattened_retries"] == 1 and det.stats["confirm_searches"] == 0


def test_a_proposal_found_only_flattened_is_confirmed_on_a_flattened_window():
    img = _scene()
    det, eng = _scripted(coarse=[[], [[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[[80.0, 80.0, 24.0, 10.0, 0.6]]])
    out = det.detect(img, None)
    assert len(out) == 1
    kind, _, patch = eng.calls[2]
    assert kind == "window"
    assert np.array_equal(patch, _flatten(img[20:180, 120:280], det._flatten_px))  # noqa: SLF001


def test_low_scores_never_become_detections():
    # scores under conf in the coarse pass are not proposals; under hint_conf in the window not boxes
    o = YoloDetector.Options()
    det, eng = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.5 * o.conf]], []], window=[])
    assert det.detect(_scene(), None) == [] and det.stats["confirm_searches"] == 0
    det, eng = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[[80.0, 80.0, 24.0, 10.0, 0.5 * o.hint_conf]]])
    assert det.detect(_scene(), None) == []


def test_explain_names_an_unconfirmed_proposal():
    det, _ = _scripted(coarse=[[[100.0, 50.0, 12.0, 5.0, 0.9]]], window=[[]])
    rep = det.explain(_scene(), None, truth_px=(199.5, 99.5))
    assert rep.stage == "unconfirmed", rep.to_json()


def test_a_fresh_hint_still_uses_the_crop_not_the_two_stage_search(heldout_frames):
    fr = heldout_frames[0]
    det = YoloDetector(YoloDetector.Options(warmup=False), _ctx(band=True))
    out = det.detect(fr.image, SearchHint(fr.pixel[0] + 3.0, fr.pixel[1], 20.0))
    assert out and det.stats["crop_searches"] == 1 and det.stats["full_searches"] == 0


# -- bad option values: one clear line --------------------------------------------------------------

@pytest.mark.parametrize("kw, msg", [
    ({"search_scale": float("nan")}, "search_scale = nan, expected a number from 0.1 to 1"),
    ({"search_scale": 0.0}, "search_scale = 0.0, expected a number from 0.1 to 1"),
    ({"search_scale": 1.5}, "search_scale = 1.5, expected"),
    ({"confirm": -1}, "confirm = -1, expected a whole number from 0 to 8"),
    ({"confirm": 9}, "confirm = 9, expected"),
    ({"confirm": True}, "confirm = True, expected"),
    ({"confirm_ratio": float("nan")}, "confirm_ratio = nan, expected a number from 0 to 1"),
    ({"confirm_ratio": -0.1}, "confirm_ratio = -0.1, expected"),
    ({"confirm_ratio": 1.5}, "confirm_ratio = 1.5, expected"),
])
def test_bad_options_in_code(kw, msg):
    with pytest.raises(ValueError, match=msg.replace("(", r"\(")):
        YoloDetector.Options(**kw)


@pytest.mark.parametrize("value, expected", [
    ("nan", "[detector.yolo] search_scale = nan: expected a finite number"),
    ("0.05", "[detector.yolo] search_scale = 0.05: must be >= 0.1"),
    ("1.5", "[detector.yolo] search_scale = 1.5: must be <= 1.0"),
    ('"half"', "[detector.yolo] search_scale = 'half': expected a number"),
])
def test_bad_search_scale_from_the_command_line_is_one_error_line(capsys, value, expected):
    rc = main(["check-config", "-c", str(EXAMPLE), "--set", f"detector.yolo.search_scale={value}"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("vistad: error: ") and expected in err[0], err


def test_bad_confirm_in_a_config_file_names_the_file(capsys, tmp_path):
    layer = tmp_path / "bad.toml"
    layer.write_text("[detector.yolo]\nconfirm = 12\n")
    rc = main(["check-config", "-c", str(EXAMPLE), "-c", str(layer)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and str(layer) in err[0] and "confirm = 12: must be <= 8" in err[0], err
