"""A picture of a twin: three orthogonal views and, with a registration, the projected view.

Drawn with OpenCV onto a numpy canvas (no matplotlib). Panels, 2 x 2:

* top (x-y, looking down -z), front (x-z, looking along +y), side (y-z, looking along -x): twin mm,
  each fitted to its panel with equal scale on both axes, a scale bar, x/y/z labels;
* the registration's image (u right, v down) with the projected centerline and numbered
  milestones, when a registration is given; otherwise a text summary of the twin.

The centerline is drawn as a line, milestones as dots numbered from 0 (every k-th label when
crowded), the inlet (s = 0) in green and the outlet in red. A branched twin also draws its whole
tree in grey behind the route, with node ids (squares: junctions, rings: ends) and edge ids
(``e3``), the ids ``vistad twin route --to-node`` takes. The file is written atomically.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from vistad import jsonio
from vistad.errors import InputError
from vistad.twin.model import Twin

BG = (255, 255, 255)
LINE = (150, 90, 30)       # BGR
MILESTONE = (40, 40, 200)
TEXT = (30, 30, 30)
INLET = (40, 160, 40)
OUTLET = (30, 30, 210)
TREE = (200, 200, 200)     # the vessel tree's edges behind the route
TREE_TEXT = (120, 120, 120)
JUNCTION = (140, 40, 140)
FONT = cv2.FONT_HERSHEY_SIMPLEX
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
MAX_LABELS = 30

# (name, horizontal axis index, vertical axis index, horizontal sign, vertical sign); image v
# grows downward, so a sign of -1 on the vertical makes "up" in mm point up on the page.
VIEWS = (
    ("top (x-y)", 0, 1, 1.0, -1.0),
    ("front (x-z)", 0, 2, 1.0, -1.0),
    ("side (y-z)", 1, 2, 1.0, -1.0),
)


def render_twin(twin: Twin, projection=None, panel_px: int = 480) -> np.ndarray:
    """The 2 x 2 picture as a BGR uint8 array of (2 panel_px) x (2 panel_px)."""
    panels = [_ortho_panel(twin, v, panel_px) for v in VIEWS]
    panels.append(_projection_panel(twin, projection, panel_px) if projection is not None else _summary_panel(twin, panel_px))
    top = np.hstack(panels[:2])
    bottom = np.hstack(panels[2:])
    img = np.vstack([top, bottom])
    # separators between panels
    img[panel_px - 1 : panel_px + 1, :] = (200, 200, 200)
    img[:, panel_px - 1 : panel_px + 1] = (200, 200, 200)
    return img


def write_image_atomic(path: str | Path, img: np.ndarray) -> None:
    """Encode by the file's suffix and write through a temp file + rename (never half a file)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in IMAGE_SUFFIXES:
        raise InputError(f"{path}: unknown image type {path.suffix!r}; expected one of {', '.join(IMAGE_SUFFIXES)}")
    ok, buf = cv2.imencode(suffix, img)
    if not ok:
        raise InputError(f"{path}: OpenCV could not encode the image as {suffix}")
    with jsonio.atomic_open(path, "image", mode="wb") as f:   # temp file, fsync, rename
        f.write(buf.tobytes())


def show_twin(twin_path: str | Path, out_path: str | Path, registration_path: str | Path | None = None,
              panel_px: int = 480) -> np.ndarray:
    """Load a twin (and registration), render, write ``out_path``; returns the image."""
    twin = Twin.load(twin_path)
    projection = None
    if registration_path is not None:
        from vistad.twin.projection import load_registration

        projection = load_registration(registration_path)
    img = render_twin(twin, projection, panel_px)
    write_image_atomic(out_path, img)
    return img


# -- panels -------------------------------------------------------------------------------------

def _fit(points_2d: np.ndarray, size: int, margin: int = 40) -> tuple[float, np.ndarray, np.ndarray]:
    """Scale (px/mm) and offsets mapping 2-D points into a square panel, equal scale on both axes."""
    lo = points_2d.min(axis=0)
    hi = points_2d.max(axis=0)
    span = np.maximum(hi - lo, 1e-6)
    scale = float(min((size - 2 * margin) / span[0], (size - 2 * margin - 20) / span[1]))
    centre = 0.5 * (lo + hi)
    return scale, centre, np.array([size / 2.0, size / 2.0 + 10.0])


def _ortho_panel(twin: Twin, view: tuple, size: int) -> np.ndarray:
    name, ih, iv, sh, sv = view
    img = np.full((size, size, 3), BG, np.uint8)
    flip = np.array([sh, sv])
    c2 = twin.centerline_mm[:, [ih, iv]] * flip
    m2 = twin.milestones_mm[:, [ih, iv]] * flip
    tree = [] if twin.graph is None else [e.centerline_mm[:, [ih, iv]] * flip for e in twin.graph.edges]
    scale, centre, pc = _fit(np.vstack([c2, m2, *tree]), size)

    def px(p: np.ndarray) -> np.ndarray:
        return (p - centre) * scale + pc

    radius_px = 2 if twin.lumen_radius_mm is None else int(round(twin.lumen_radius_mm * scale))
    for e2 in tree:
        _polyline(img, px(e2), TREE, max(2, min(radius_px, 6)))
    _polyline(img, px(c2), LINE, max(2, min(radius_px, 6)))
    _milestones(img, px(m2))
    _ends(img, px(c2))
    if twin.graph is not None:
        _graph_labels(img, twin.graph, lambda p: px(np.asarray(p)[[ih, iv]] * flip))
    axes = "xyz"
    cv2.putText(img, name, (10, 22), FONT, 0.6, TEXT, 1, cv2.LINE_AA)
    cv2.putText(img, f"{axes[ih]} ->", (size - 70, size - 12), FONT, 0.45, TEXT, 1, cv2.LINE_AA)
    cv2.putText(img, f"{axes[iv]} ^", (10, size - 36), FONT, 0.45, TEXT, 1, cv2.LINE_AA)
    _scale_bar(img, scale, size)
    return img


def _projection_panel(twin: Twin, projection, size: int) -> np.ndarray:
    img = np.full((size, size, 3), BG, np.uint8)
    w, h = projection.image_size
    scale = min((size - 40) / w, (size - 60) / h)
    off = np.array([(size - w * scale) / 2.0, 30 + (size - 30 - h * scale) / 2.0])
    x0, y0 = off
    cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w * scale), int(y0 + h * scale)), (120, 120, 120), 1)

    def project(points: np.ndarray) -> np.ndarray:
        uv = np.asarray(projection.project(points), dtype=float)
        if hasattr(projection, "depth_mm"):
            uv[projection.depth_mm(points) <= 0] = np.nan  # behind the source: not on the image
        return uv * scale + off

    c = project(twin.centerline_mm)
    m = project(twin.milestones_mm)
    if twin.graph is not None:
        for e in twin.graph.edges:
            _polyline(img, project(e.centerline_mm), TREE, 2)
    _polyline(img, c, LINE, 2)
    _milestones(img, m)
    _ends(img, c)
    if twin.graph is not None:
        _graph_labels(img, twin.graph, lambda p: project(np.asarray(p, dtype=float)[None, :])[0])
    cv2.putText(img, f"projected ({projection.model}, {w}x{h} px)", (10, 22), FONT, 0.6, TEXT, 1, cv2.LINE_AA)
    return img


def _summary_panel(twin: Twin, size: int) -> np.ndarray:
    img = np.full((size, size, 3), BG, np.uint8)
    prov = twin.provenance or {}
    src = prov.get("source", {}) if isinstance(prov.get("source"), dict) else {}
    lines = [
        "vistad twin",
        f"source: {src.get('file', '?')}",
        f"length: {twin.length_mm:.2f} mm",
        _spacing_line(twin),
        f"milestones: {twin.n_milestones}",
        f"worst mismatch: {prov.get('worst_mismatch_deg', '?')} deg",
        f"lumen radius: {twin.lumen_radius_mm:.3g} mm" if twin.lumen_radius_mm else "lumen radius: -",
        f"warnings: {len(prov.get('warnings', []) or [])}",
        "",
        *([f"tree: {len(twin.graph.nodes)} nodes ({len(twin.graph.junctions)} junctions), {len(twin.graph.edges)} edges",
           f"route: edges {(twin.route or {}).get('edges')}"] if twin.graph is not None else []),
        "green = inlet (s = 0), red = outlet",
        "no registration given",
    ]
    for k, text in enumerate(lines):
        cv2.putText(img, text, (20, 40 + 28 * k), FONT, 0.6 if k else 0.75, TEXT, 1, cv2.LINE_AA)
    return img


def _spacing_line(twin: Twin) -> str:
    rule = (twin.provenance or {}).get("spacing") or {}
    if isinstance(rule, dict) and str(rule.get("rule", "")).startswith("adaptive"):
        return (f"spacing: adaptive {rule.get('spacing_min_mm', 0):.3g}..{rule.get('spacing_max_mm', 0):.3g} mm "
                f"(mean {twin.spacing_mm:.3g})")
    return f"spacing: {twin.spacing_mm:.3g} mm"


# -- mismatch along s ---------------------------------------------------------------------------

SERIES_COLORS = ((150, 90, 30), (40, 150, 40), (40, 40, 200), (160, 40, 160))


def render_mismatch(series: dict[str, tuple[np.ndarray, np.ndarray]], tolerance_deg: float, title: str = "",
                    size: tuple[int, int] = (960, 480)) -> np.ndarray:
    """A plot of mismatch (deg) against s (mm), one line per named series, with the tolerance
    as a dashed line; BGR uint8. The legend gives each series' worst value."""
    w, h = size
    img = np.full((h, w, 3), BG, np.uint8)
    x0, y0, x1, y1 = 70, 40, w - 20, h - 50
    smax = max(float(np.max(s)) for s, _ in series.values())
    ymax = max(tolerance_deg * 1.5, max(float(np.max(m)) for _, m in series.values()) * 1.1, 1.0)
    ymax = 5.0 * math.ceil(ymax / 5.0)

    def px(s, m):
        return np.stack([x0 + (x1 - x0) * np.asarray(s) / max(smax, 1e-9), y1 - (y1 - y0) * np.asarray(m) / ymax], axis=1)

    cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
    for k in range(0, int(ymax) + 1, 5):
        y = int(round(y1 - (y1 - y0) * k / ymax))
        cv2.line(img, (x0 - 4, y), (x0, y), TEXT, 1)
        cv2.putText(img, f"{k}", (x0 - 34, y + 5), FONT, 0.42, TEXT, 1, cv2.LINE_AA)
    step = 10 ** math.floor(math.log10(max(smax, 1.0) / 2))
    for f in (5, 2, 1):
        if smax / (f * step) >= 4:
            step *= f
            break
    for k in np.arange(0.0, smax + 1e-9, step):
        x = int(round(x0 + (x1 - x0) * k / smax))
        cv2.line(img, (x, y1), (x, y1 + 4), TEXT, 1)
        cv2.putText(img, f"{k:g}", (x - 10, y1 + 20), FONT, 0.42, TEXT, 1, cv2.LINE_AA)
    ty = int(round(y1 - (y1 - y0) * tolerance_deg / ymax))
    for xa in range(x0, x1, 12):
        cv2.line(img, (xa, ty), (min(xa + 6, x1), ty), (0, 0, 0), 1)
    cv2.putText(img, f"tolerance {tolerance_deg:.2f} deg", (x1 - 190, ty - 6), FONT, 0.42, TEXT, 1, cv2.LINE_AA)
    for k, (name, (s, m)) in enumerate(series.items()):
        color = SERIES_COLORS[k % len(SERIES_COLORS)]
        _polyline(img, px(s, m), color, 2)
        cv2.putText(img, f"{name} (worst {float(np.max(m)):.2f} deg)", (x0 + 10, y0 + 20 + 20 * k), FONT, 0.5, color, 1, cv2.LINE_AA)
    cv2.putText(img, title or "held-axis mismatch along the path", (x0, 26), FONT, 0.6, TEXT, 1, cv2.LINE_AA)
    cv2.putText(img, "s (mm)", ((x0 + x1) // 2 - 20, h - 10), FONT, 0.5, TEXT, 1, cv2.LINE_AA)
    cv2.putText(img, "deg", (8, (y0 + y1) // 2), FONT, 0.5, TEXT, 1, cv2.LINE_AA)
    return img


# -- drawing helpers ----------------------------------------------------------------------------

def _finite_runs(p: np.ndarray) -> list[np.ndarray]:
    ok = np.all(np.isfinite(p), axis=1)
    runs, cur = [], []
    for k in range(len(p)):
        if ok[k]:
            cur.append(p[k])
        elif cur:
            runs.append(np.array(cur))
            cur = []
    if cur:
        runs.append(np.array(cur))
    return runs


def _polyline(img: np.ndarray, p: np.ndarray, color: tuple, thickness: int) -> None:
    for run in _finite_runs(p):
        if len(run) >= 2:
            pts = np.clip(np.round(run * 16), -2**24, 2**24).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, color, thickness, cv2.LINE_AA, shift=4)


def _milestones(img: np.ndarray, p: np.ndarray) -> None:
    every = max(1, math.ceil(len(p) / MAX_LABELS))
    for i, q in enumerate(p):
        if not np.all(np.isfinite(q)) or np.any(np.abs(q) > 1e6):
            continue
        x, y = int(round(q[0])), int(round(q[1]))
        cv2.circle(img, (x, y), 3, MILESTONE, -1, cv2.LINE_AA)
        if i % every == 0 or i == len(p) - 1:
            cv2.putText(img, str(i), (x + 4, y - 4), FONT, 0.38, MILESTONE, 1, cv2.LINE_AA)


def _graph_labels(img: np.ndarray, graph, to_px) -> None:
    """Node ids of a vessel tree: junctions as squares, ends as rings, the id beside each, and
    each edge's id at its middle (``e3``); ``twin route --to-node`` takes the node ids."""
    for e in graph.edges:
        q = to_px(e.centerline_mm[len(e.centerline_mm) // 2])
        if np.all(np.isfinite(q)) and np.all(np.abs(q) < 1e6):
            cv2.putText(img, f"e{e.id}", (int(round(q[0])) + 5, int(round(q[1])) + 14), FONT, 0.4, TREE_TEXT, 1, cv2.LINE_AA)
    for n in graph.nodes:
        q = to_px(n.position_mm)
        if not (np.all(np.isfinite(q)) and np.all(np.abs(q) < 1e6)):
            continue
        x, y = int(round(q[0])), int(round(q[1]))
        if n.kind == "junction":
            cv2.rectangle(img, (x - 5, y - 5), (x + 5, y + 5), JUNCTION, 2, cv2.LINE_AA)
        else:
            cv2.circle(img, (x, y), 5, JUNCTION, 1, cv2.LINE_AA)
        cv2.putText(img, str(n.id), (x + 7, y - 7), FONT, 0.55, JUNCTION, 2, cv2.LINE_AA)


def _ends(img: np.ndarray, p: np.ndarray) -> None:
    runs = _finite_runs(p)
    if not runs:
        return
    for q, color in ((runs[0][0], INLET), (runs[-1][-1], OUTLET)):
        if np.all(np.abs(q) < 1e6):
            cv2.circle(img, (int(round(q[0])), int(round(q[1]))), 6, color, 2, cv2.LINE_AA)


def _scale_bar(img: np.ndarray, px_per_mm: float, size: int) -> None:
    target = (size * 0.25) / px_per_mm
    nice = 10 ** math.floor(math.log10(target))
    for f in (5, 2, 1):
        if f * nice <= target:
            nice *= f
            break
    length = int(round(nice * px_per_mm))
    x1, y = size - 20, size - 34
    cv2.line(img, (x1 - length, y), (x1, y), TEXT, 2)
    cv2.putText(img, f"{nice:g} mm", (x1 - length, y - 6), FONT, 0.45, TEXT, 1, cv2.LINE_AA)
