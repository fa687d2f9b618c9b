"""``fluorokin register``: register one or two models to one single-plane or biplane frame.

::

    fluorokin register IMAGE [IMAGE2] --calibration CAL [--calibration2 CAL2]
        --model MODEL --init x,y,z,zrot,xrot,yrot [--model MODEL2 --init ...]
        --out RESULT.json [--method auto|lm|cubic|pattern] [--scale]

Poses (``--init`` and the result) are JointTrack ``JT_EULER_312`` (mm, deg), model -> camera 1.
For a ``JT_INTCALIB`` camera 1 that frame has the source at the origin, y up and the beam
along -z; for a MayaCam 2.0 camera 1 it is camera 1's OpenCV frame (x right, y down, z
forward), and camera 2 is placed relative to it (:func:`recon.camera.rebase_to_first_camera`).

RESULT.json holds ``pose_jts`` (6 numbers), ``matrix`` (4x4), ``cost``, ``iterations``,
``seconds`` and, with ``--scale``, ``scale`` -- all of the first model -- and a ``models`` list
with the same keys per model, plus ``converged``, ``flags`` (reasons to review the result),
``terms``, ``std_jts`` (1-sigma per JointTrack DOF) and ``method``. A flagged result is
written and also reported on stderr; bad input (sizes that disagree, a model outside the
field of view at its initial pose, an image without usable edges) is an error (exit 2).

The command lives here (``sessions``) so that the CLI module only wires it:
``viewer.cli.build_parser`` calls :func:`add_register_parser`.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

__all__ = ["add_register_parser", "cmd_register", "run_register", "result_json"]

METHOD_CHOICES = ("auto", "lm", "cubic", "pattern")


def add_register_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "register", help="register one or two models to one frame (single-plane or biplane)",
        description="Find the pose of one or two models (femur and tibia, or implant components) in one "
                    "single-plane or biplane frame by 2-D/3-D registration of their projected outlines "
                    "to the image edges.",
    )
    p.add_argument("image", help="the frame from camera 1 (TIFF/PNG/JPEG)")
    p.add_argument("image2", nargs="?", help="the same instant from camera 2 (biplane)")
    p.add_argument("--calibration", required=True, help="camera 1: JT_INTCALIB or MayaCam 2.0 (detected from content)")
    p.add_argument("--calibration2", help="camera 2: MayaCam 2.0 (biplane)")
    p.add_argument("--model", action="append", required=True, help="STL/PLY/OBJ model, mm (repeat for a second bone)")
    p.add_argument("--init", action="append", required=True,
                   help="initial pose x,y,z,zrot,xrot,yrot (mm, deg; JT_EULER_312, model -> camera 1), one per --model")
    p.add_argument("--out", required=True, help="RESULT.json to write")
    p.add_argument("--method", choices=METHOD_CHOICES, default="auto",
                   help="optimiser: auto (Levenberg-Marquardt, pattern-search fallback), lm, cubic "
                        "(Fregly's univariate cubic-fit search; slower), pattern (default: %(default)s)")
    p.add_argument("--scale", action="store_true", help="also fit an isotropic scale factor per model (Zhang)")
    p.add_argument("--starts", default="auto", help="auto, single, mirror, grid64 or a number of extra random starts")
    p.add_argument("--contour", choices=("outer", "all"), default="outer",
                   help="model outline only (implants; default) or with internal contours (bones)")
    p.add_argument("--edge-offset", type=float, default=None, metavar="PX",
                   help="edge-bias correction: image edges lie this many px inside the true outline (default 0.5)")
    p.add_argument("--edge-offset-model", choices=("constant", "profile"), default="constant",
                   help="constant: --edge-offset everywhere (implants; default); profile: plus the per-point "
                        "variation predicted from the model's attenuation profile (bone; recon.edge_offsets)")
    p.add_argument("--canny", default=None, metavar="LOW,HIGH", help="Canny thresholds, 8-bit units (default 10,30)")
    p.add_argument("--sigma", type=float, default=None, metavar="PX", help="Gaussian sigma before Canny (default 1)")
    p.add_argument("--progress", action="store_true", help="print every iteration on stderr")
    p.set_defaults(func=cmd_register)


def cmd_register(args) -> int:
    payload, result = run_register(
        images=[args.image] + ([args.image2] if args.image2 else []),
        calibrations=[args.calibration] + ([args.calibration2] if args.calibration2 else []),
        models=args.model, inits=args.init, method=args.method, fit_scale=args.scale, starts=args.starts,
        contour=args.contour, edge_offset_px=args.edge_offset, edge_offset_model=args.edge_offset_model,
        canny=args.canny, sigma_px=args.sigma,
        progress=_stderr_progress if args.progress else None,
    )
    from sessions.atomic import atomic_write_text

    atomic_write_text(args.out, json.dumps(payload, indent=2) + "\n")
    first = payload["models"][0]
    pose = ", ".join(f"{v:.3f}" for v in first["pose_jts"])
    views = len(payload["views"])
    print(f"wrote {args.out}: {len(payload['models'])} model(s), {views} view(s), {payload['iterations']} iterations "
          f"in {payload['seconds']:.2f} s, cost {payload['cost']:.4g}; {first['name']} pose_jts {pose}")
    if payload["flags"]:
        print(f"fluorokin register: warning: the result is flagged for review: {', '.join(payload['flags'])}",
              file=sys.stderr)
    return 0


def _stderr_progress(progress) -> None:
    print(f"  {progress.iteration:4d}  {progress.stage:40s}  cost {progress.cost:.5g}", file=sys.stderr)


def _parse_canny(text):
    if text is None:
        return None
    parts = str(text).split(",")
    try:
        low, high = (float(p) for p in parts)
    except ValueError:
        raise ValueError(f"--canny {text!r}: expected LOW,HIGH (8-bit gradient units)") from None
    if not 0 <= low <= high:
        raise ValueError(f"--canny {text!r}: need 0 <= LOW <= HIGH")
    return low, high


def _model_names(paths) -> list[str]:
    names = []
    for i, p in enumerate(paths):
        stem = Path(p).stem
        name = stem if stem not in names else f"{stem}_{i + 1}"
        names.append(name)
    return names


def run_register(*, images, calibrations, models, inits, method="auto", fit_scale=False, starts="auto",
                 contour="outer", edge_offset_px=None, edge_offset_model="constant", canny=None, sigma_px=None,
                 progress=None):
    """Read the files, register, and return ``(payload dict for RESULT.json, RegistrationResult)``."""
    from recon.camera import rebase_to_first_camera
    from recon.costs import frame_evidence
    from recon.register import RegistrationOptions, register_frame
    from sessions.calibration import detect_calibration_format, read_calibration
    from sessions.images import read_image
    from sessions.models import load_mesh
    from sessions.pose_files import parse_jt_euler312

    if len(images) != len(calibrations):
        raise ValueError(f"give one calibration per image: {len(images)} image(s), {len(calibrations)} calibration(s) "
                         "(a second image needs --calibration2, and --calibration2 needs a second image)")
    if len(models) != len(inits):
        raise ValueError(f"give one --init per --model (got {len(models)} models and {len(inits)} initial poses)")
    if not 1 <= len(models) <= 2:
        raise ValueError(f"register one or two models at a time, got {len(models)}")
    if len(images) == 2 and any(detect_calibration_format(c) != "mayacam" for c in calibrations):
        raise ValueError("biplane registration needs MayaCam 2.0 calibrations for both cameras "
                         "(a JT_INTCALIB file has no extrinsics to place camera 2 relative to camera 1)")
    frames = [read_image(p) for p in images]
    cams = [read_calibration(c, image_size=(f.shape[1], f.shape[0]), name=f"cam{i + 1}")
            for i, (c, f) in enumerate(zip(calibrations, frames))]
    cams = rebase_to_first_camera(cams)
    names = _model_names(models)
    meshes = {n: load_mesh(p, kind="other", name=n) for n, p in zip(names, models)}
    init = {n: parse_jt_euler312(t, "--init") for n, t in zip(names, inits)}
    ev_kwargs = {}
    if sigma_px is not None:
        ev_kwargs["sigma_px"] = float(sigma_px)
    thresholds = _parse_canny(canny)
    if thresholds is not None:
        ev_kwargs["low"], ev_kwargs["high"] = thresholds
    views = [frame_evidence(f, c, **ev_kwargs) for f, c in zip(frames, cams)]
    try:
        n_starts = int(starts)
    except (TypeError, ValueError):
        n_starts = None
    opt_kwargs = dict(method=method, fit_scale=bool(fit_scale), starts=n_starts if n_starts is not None else starts,
                      contour=contour, edge_offset_model=edge_offset_model)
    if edge_offset_px is not None:
        opt_kwargs["edge_offset_px"] = float(edge_offset_px)
    options = RegistrationOptions(**opt_kwargs)
    result = register_frame(meshes, views, init, options=options, callback=progress)
    return result_json(result, names, fit_scale, [str(p) for p in models], [str(p) for p in images]), result


def result_json(result, names, fit_scale: bool, model_paths=None, image_paths=None) -> dict:
    """RESULT.json for a :class:`recon.register.RegistrationResult` (first model's keys at the top)."""
    import numpy as np

    per_model = []
    for i, name in enumerate(names):
        pose = result.poses[name]
        entry = {
            "name": name,
            "pose_jts": [float(v) for v in pose.as_jt_euler312()],
            "matrix": np.asarray(pose.matrix, float).tolist(),
            "std_jts": result.std_jts.get(name, {}),
            "std_local": result.std_local.get(name, {}),
        }
        if model_paths is not None:
            entry["model"] = model_paths[i]
        if fit_scale and result.scales is not None:
            entry["scale"] = float(result.scales[name])
            entry["scale_centre_mm"] = list(result.centres_mm[name])
        per_model.append(entry)
    first = per_model[0]
    payload = {
        "pose_jts": first["pose_jts"],
        "matrix": first["matrix"],
        "cost": float(result.cost),
        "iterations": int(result.iterations),
        "seconds": float(result.seconds),
    }
    if fit_scale:
        payload["scale"] = first.get("scale", 1.0)
    payload.update({
        "pose_convention": "JT_EULER_312: x, y, z (mm), z_rot, x_rot, y_rot (deg), R = Rz Rx Ry, model -> camera 1",
        "models": per_model,
        "converged": bool(result.converged),
        "flags": list(result.flags),
        "terms": {k: float(v) for k, v in result.terms.items()},
        "std_jts": first["std_jts"],
        "inlier_fraction": dict(result.inlier_fraction),
        "method": result.method,
        "evaluations": int(result.evaluations),
        "starts": [{"label": s.label, "cost": float(s.cost), "iterations": int(s.iterations)} for s in result.starts],
        "best_start": int(result.best_start),
        "views": list(image_paths) if image_paths is not None else [],
    })
    if fit_scale:
        payload["scale_note"] = "scaled model: X = R (c + scale (X_model - c)) + t, c = scale_centre_mm (model frame)"
    return payload
