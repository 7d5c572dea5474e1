"""``vistad register``: fit the registration (twin mm -> image px) from fiducial pairs.

    vistad register --twin TWIN.json --fiducials F.json -o REG.json [--model perspective|affine]

Reads the fiducials file (format in :mod:`vistad.twin.registration`), fits the model (the
``--model`` flag wins over the file's ``model``), writes REG.json atomically and prints the
reprojection RMS in px and mm. The twin is used for a sanity check and an error budget: the
share of its centreline that projects inside the image (none inside is an error), and the 1-sigma
image error the fit predicts over the twin's extent (fiducial noise propagated through the fit).
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

import numpy as np
import structlog

from vistad import jsonio
from vistad.errors import InputError
from vistad.twin.model import Twin
from vistad.twin.registration import MODELS, fiducials_provenance, load_fiducials, register_fiducials, write_registration

log = structlog.get_logger(__name__)


def register(subparsers: Any) -> None:
    p = subparsers.add_parser("register", help="fit the image registration from fiducial pairs")
    p.add_argument("--twin", required=True, metavar="TWIN.json", help="the twin (sanity check and error over its extent)")
    p.add_argument("--fiducials", required=True, metavar="F.json", help="fiducial pairs: twin mm <-> image px")
    p.add_argument("-o", "--output", required=True, metavar="REG.json")
    p.add_argument("--model", choices=MODELS, help="projection model (default: the fiducials file's, else perspective)")
    p.set_defaults(func=register_command)


def register_command(args: argparse.Namespace) -> int:
    jsonio.check_output_path(args.output, "registration file")  # before the work, not after
    twin = Twin.load(args.twin)
    fid = load_fiducials(args.fiducials)
    reg = register_fiducials(fid, args.model)
    P = reg.projection
    pts = twin.centerline_mm
    uv = P.project(pts)
    w, h = P.image_size
    inside = np.all(np.isfinite(uv), axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1)
    if hasattr(P, "depth_mm"):
        inside &= P.depth_mm(pts) > 0
    share = float(inside.mean())
    if share == 0.0:
        raise InputError(
            f"{args.fiducials}: the fitted registration projects no point of the twin {args.twin} inside the "
            f"{w}x{h} image; expected fiducials and twin in the same frame (check units and axes)"
        )
    pred = reg.predicted_error_px(pts)
    provenance = {**fiducials_provenance(fid), "twin_file": str(args.twin)}
    twin_check: dict[str, Any] = {"inside_image_fraction": round(share, 4)}
    if pred is not None:
        twin_check["predicted_error_px"] = {"mean": round(float(pred.mean()), 4), "max": round(float(pred.max()), 4)}
    write_registration(args.output, dataclasses.replace(reg, extra={**reg.extra, "twin_check": twin_check}), provenance)
    mmpp = P.mm_per_px(pts.mean(axis=0))
    print(f"{args.output}: {reg.projection.model} registration from {reg.n_fiducials} fiducials: "
          f"RMS {reg.rms_px:.3f} px = {reg.rms_mm:.4f} mm (max {reg.max_px:.3f} px); {mmpp:.4f} mm/px at the twin")
    line = f"twin: {100 * share:.1f}% of the centreline inside the image"
    if pred is not None:
        line += f"; predicted error over the twin (1 sigma) {pred.mean():.3f} px mean, {pred.max():.3f} px max"
    print(line)
    if reg.note:
        print(f"note: {reg.note}")
    if share < 1.0:
        print(f"warning: {100 * (1 - share):.1f}% of the twin projects outside the image")
    log.info("registration_written", path=str(args.output), model=reg.projection.model, rms_px=round(reg.rms_px, 4),
             n_fiducials=reg.n_fiducials, inside=round(share, 4))
    return 0
