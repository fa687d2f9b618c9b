"""``fluorokin calibrate``: distortion from bead-grid images, cameras from a 3-D calibration object.

::

    fluorokin calibrate GRID_IMAGES... --grid SPEC --out CAL
        [--intrinsics CAL_FILE] [--camera NAME]
        [--cube SPEC --cube-image CAM=IMAGE ... (--init CAM=CAL | --cube-ref CAM=CSV) ...]
        [--method polynomial|lwm|tps] [--degree N] [--bead-radius PX] [--polarity dark|bright]
        [--square-pixels] [--study STUDY] [--report REPORT.json]

GRID_IMAGES are frames of a bead grid (a plate of beads on a square lattice in front of the
image intensifier), ``IMAGE`` for a single camera (named by ``--camera``, default ``cam1``)
or ``CAM=IMAGE`` (repeatable: several images of one camera are fitted together). Per camera
the beads are detected (:func:`recon.beads.detect_beads`), matched to the lattice and a
smooth warp observed -> ideal pixels is fitted (:func:`recon.distortion.fit_grid_distortion`).

``--grid SPEC``: ``ROWSxCOLS@PITCH_MM`` (e.g. ``11x15@15``) or a JSON file ``{"rows": 11,
"cols": 15, "pitch_mm": 15}``; the plate may be larger than the field of view, but a lattice
found larger than the plate is an error (a specification that does not match the image).

Cameras:

* ``--intrinsics CAL_FILE`` (JT_INTCALIB or MayaCam 2.0 of a single camera): known
  intrinsics; the Brown-Conrady model is fitted for its K and CAL is that camera.
* ``--cube SPEC`` (JSON ``{"points_mm": [[x, y, z], ...]}`` or CSV ``x,y,z`` rows, the 3-D
  calibration object's beads in its own frame) with one ``--cube-image CAM=IMAGE`` per camera:
  the cube's beads are detected, undistorted with the camera's warp, identified -- from an
  approximate camera ``--init CAM=CAL`` in the cube's frame (a nominal rig or an earlier
  calibration with the cube in the same fixture) or from at least 6 reference beads
  ``--cube-ref CAM=CSV`` (rows ``bead_index,u,v``, the clicked pixel centres) -- and each camera
  is calibrated by DLT + Levenberg-Marquardt; two or more cameras are then bundle-adjusted
  together (:func:`recon.calibrate.calibrate_biplane`) and expressed with camera 1's frame as
  the world.

Output: for one camera CAL is its MayaCam 2.0 file (written when a camera is known:
``--intrinsics`` or ``--cube``) and ``CAL``'s sibling ``<stem>.distortion.json`` the distortion
model (read automatically next to CAL by every command, see :mod:`sessions.calibration`);
``--out X.distortion.json`` writes only the distortion model. For several cameras CAL is a
folder receiving ``<cam>.txt`` and ``<cam>.distortion.json``. ``--study STUDY`` also stores
the distortion (and the cube calibration) with the study's cameras of the same names (one
undoable event each, :meth:`sessions.store.Study.set_camera`).

Bad input -- too few beads found, a grid specification that does not match the image,
degenerate geometry (collinear beads, a coplanar "cube") -- is one line on stderr that says
what was found, exit code 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["add_calibrate_parser", "cmd_calibrate", "run_calibrate"]


def add_calibrate_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "calibrate", help="distortion from bead-grid images; camera calibration from a 3-D bead cube",
        description="Measure the image-intensifier distortion of each camera from bead-grid images and, with a "
                    "3-D calibration object, calibrate the cameras (single-plane or biplane).",
    )
    p.add_argument("grid_images", nargs="+", metavar="GRID_IMAGE",
                   help="bead-grid frame: IMAGE (single camera) or CAM=IMAGE (repeat per image and camera)")
    p.add_argument("--grid", required=True, metavar="SPEC",
                   help="the bead grid: ROWSxCOLS@PITCH_MM (e.g. 11x15@15) or a JSON file {rows, cols, pitch_mm}")
    p.add_argument("--out", required=True, metavar="CAL",
                   help="MayaCam 2.0 file (one camera; the distortion goes to <stem>.distortion.json next to it), "
                        "X.distortion.json (distortion only) or a folder (several cameras)")
    p.add_argument("--camera", default="cam1", help="name of the camera of plain GRID_IMAGE arguments (default cam1)")
    p.add_argument("--intrinsics", metavar="CAL_FILE",
                   help="known intrinsics of the (single) camera, JT_INTCALIB or MayaCam 2.0")
    p.add_argument("--cube", metavar="SPEC", help="3-D calibration object: JSON {points_mm: [[x,y,z],...]} or CSV x,y,z")
    p.add_argument("--cube-image", action="append", default=[], metavar="CAM=IMAGE", help="the cube seen by CAM")
    p.add_argument("--init", action="append", default=[], metavar="CAM=CAL",
                   help="approximate camera CAM in the cube's frame (MayaCam 2.0 or JT_INTCALIB), to identify its beads")
    p.add_argument("--cube-ref", action="append", default=[], metavar="CAM=CSV",
                   help="reference beads of the cube in CAM's image: rows bead_index,u,v (at least 6)")
    p.add_argument("--method", choices=("polynomial", "lwm", "tps"), default="polynomial",
                   help="distortion warp (default: %(default)s)")
    p.add_argument("--degree", type=int, default=5, help="polynomial degree of the warp (default: %(default)s)")
    p.add_argument("--bead-radius", type=float, default=None, metavar="PX",
                   help="expected bead image radius in pixels (default: any from 1 to 12 px)")
    p.add_argument("--polarity", choices=("dark", "bright"), default="dark",
                   help="beads darker (fluoroscopy) or brighter than their surroundings (default: %(default)s)")
    p.add_argument("--square-pixels", action="store_true", help="cube calibration: one focal length (fx = fy)")
    p.add_argument("--study", metavar="STUDY", help="also store the results with this study's cameras")
    p.add_argument("--report", metavar="REPORT.json", help="write the numbers as JSON")
    p.set_defaults(func=cmd_calibrate)


def _pairs(items, option: str, default_name: str | None = None) -> list[tuple[str, str]]:
    from .calibration import CalibrationFileError

    out = []
    for item in items:
        if "=" in item and not Path(item).exists():
            name, _, value = item.partition("=")
            if not name or not value:
                raise CalibrationFileError(f"{option} {item!r}: expected CAM=PATH")
            out.append((name, value))
        elif default_name is not None:
            out.append((default_name, item))
        else:
            raise CalibrationFileError(f"{option} {item!r}: expected CAM=PATH")
    return out


def _read_refs(path) -> tuple[np.ndarray, np.ndarray]:
    from .calibration import CalibrationFileError

    rows = []
    for k, line in enumerate(Path(path).read_text().splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = [t for t in line.replace(";", ",").replace("\t", ",").split(",") if t.strip()]
        try:
            vals = [float(t) for t in parts]
        except ValueError:
            if not rows:
                continue  # header
            raise CalibrationFileError(f"{path}: line {k + 1} is not bead_index,u,v: {line[:60]!r}") from None
        if len(vals) != 3 or vals[0] != int(vals[0]):
            raise CalibrationFileError(f"{path}: line {k + 1} must be bead_index,u,v")
        rows.append(vals)
    if len(rows) < 6:
        raise CalibrationFileError(f"{path}: {len(rows)} reference bead(s); at least 6 are needed to resect a camera")
    a = np.asarray(rows, float)
    return a[:, 0].astype(int), a[:, 1:]


def run_calibrate(grid_images: dict, spec, out: Path, *, intrinsics=None, cube=None, cube_images=None, inits=None,
                  refs=None, method: str = "polynomial", degree: int = 5, bead_radius_px: float | None = None,
                  polarity: str = "dark", square_pixels: bool = False, study=None, echo=print) -> dict:
    """The calibration behind the command (see the module notes); returns the report dict.

    ``grid_images``: camera name -> list of image paths; ``cube``: path of the object spec;
    ``cube_images``/``inits``/``refs``: camera name -> path.
    """
    from recon.beads import BeadDetectionSettings, TooFewBeadsError, detect_beads
    from recon.calibrate import CalibrationError, calibrate_biplane, calibrate_camera, match_object
    from recon.camera import rebase_to_first_camera
    from recon.distortion import fit_grid_distortion

    from .calibration import (
        CalibrationFileError, distortion_path_for, read_calibration, read_cube_spec, write_distortion, write_mayacam,
    )
    from .images import read_image

    cube_images, inits, refs = dict(cube_images or {}), dict(inits or {}), dict(refs or {})
    names = list(grid_images)
    if not names:
        raise CalibrationFileError("no grid images given")
    settings = (BeadDetectionSettings.for_radius(bead_radius_px, polarity=polarity) if bead_radius_px
                else BeadDetectionSettings(polarity=polarity))
    out = Path(out)
    multi = len(names) > 1 or (cube is not None and len(cube_images) > 1)
    if multi and out.suffix:
        raise CalibrationFileError(f"--out {out}: several cameras ({', '.join(names)}) need a folder, not a file")
    if intrinsics is not None and multi:
        raise CalibrationFileError("--intrinsics is for a single camera; for several cameras use --cube")
    if cube is not None:
        missing = [n for n in names if n not in cube_images]
        extra = [n for n in cube_images if n not in names]
        if missing or extra:
            raise CalibrationFileError(
                f"--cube: give one --cube-image per camera with grid images ({', '.join(names)}); "
                + (f"missing {', '.join(missing)}" if missing else f"no grid images for {', '.join(extra)}"))
        for n in names:
            if n not in inits and n not in refs:
                raise CalibrationFileError(f"--cube: camera {n!r} needs --init {n}=CAL (approximate camera in the "
                                           f"cube's frame) or --cube-ref {n}=CSV (reference beads) to identify its beads")

    report = {"grid": str(spec), "method": method, "cameras": {}}
    distortions, sizes = {}, {}
    for name in names:
        dets = []
        for path in grid_images[name]:
            img = read_image(path)
            det = detect_beads(img, settings)
            try:
                det.require(9, f"{path}")
            except TooFewBeadsError as exc:
                raise TooFewBeadsError(f"{exc} (a bead grid needs at least 9)") from None
            dets.append(det)
            size = (img.shape[1], img.shape[0])
            if name in sizes and sizes[name] != size:
                raise CalibrationFileError(f"{path}: {size[0]}x{size[1]}, but camera {name!r}'s other grid images are "
                                           f"{sizes[name][0]}x{sizes[name][1]}")
            sizes[name] = size
        known = None
        if intrinsics is not None:
            known = read_calibration(intrinsics, image_size=sizes[name], name=name, distortion=None)
        try:
            cal = fit_grid_distortion(dets, spec, image_size=sizes[name], camera=known, method=method, degree=degree)
        except ValueError as exc:
            raise type(exc)(f"camera {name!r}, {exc}") from None
        distortions[name] = cal
        report["cameras"][name] = {
            "image_size": list(sizes[name]), "grid_images": [str(p) for p in grid_images[name]],
            "beads_found": [len(d) for d in dets], "per_image": list(cal.per_image),
            "warp_rms_px": cal.warp.fit_rms_px, "warp_rejected": cal.warp.n_rejected,
        }
        for path, pi in zip(grid_images[name], cal.per_image):
            echo(f"{name}: {Path(path).name}: {pi['beads_found']} beads found, {pi['beads_matched']} on a "
                 f"{pi['lattice'][0]} x {pi['lattice'][1]} lattice (spacing {pi['spacing_px']:.1f} px); distortion up "
                 f"to {pi['max_displacement_px']:.2f} px, {pi['warp_rms_px']:.3f} px RMS after correction")

    cameras = {}
    if intrinsics is not None:
        cameras[names[0]] = rebase_to_first_camera([distortions[names[0]].apply_to(known)])[0]
    if cube is not None:
        points, _diameter = read_cube_spec(cube)
        observations, singles = [], {}
        for name in names:
            img = read_image(cube_images[name])
            if (img.shape[1], img.shape[0]) != sizes[name]:
                raise CalibrationFileError(f"{cube_images[name]}: {img.shape[1]}x{img.shape[0]}, but camera {name!r}'s "
                                           f"grid images are {sizes[name][0]}x{sizes[name][1]}")
            det = detect_beads(img, settings).require(6, str(cube_images[name]))
            ideal = distortions[name].warp.undistort_points(det.centres_px)
            if name in refs:
                idx, ref_px = _read_refs(refs[name])
                if idx.max() >= len(points) or idx.min() < 0:
                    raise CalibrationFileError(f"{refs[name]}: bead indices must be 0..{len(points) - 1}")
                ref_ideal = distortions[name].warp.undistort_points(ref_px)
                start = calibrate_camera(points[idx], ref_ideal, sizes[name], name=name, square_pixels=square_pixels).camera
            else:
                start = read_calibration(inits[name], image_size=sizes[name], name=name, distortion=None)
            try:
                match = match_object(points, ideal, start)
            except CalibrationError as exc:
                raise type(exc)(f"{cube_images[name]}: {exc}") from None
            observations.append((match.object_index, ideal[match.detection_index]))
            singles[name] = match
            echo(f"{name}: cube {Path(cube_images[name]).name}: {len(det)} beads found, {len(match)} of {len(points)} "
                 f"identified, {match.rms_px:.3f} px RMS (single camera)")
        if len(names) >= 2:
            bc = calibrate_biplane(points, observations, [sizes[n] for n in names], names=names,
                                   square_pixels=square_pixels)
            world = bc.cameras
            rms = bc.rms_px
            report["biplane"] = {"rms_px": bc.rms_all_px, "object_to_world": bc.object_to_world.tolist()}
        else:
            cal1 = calibrate_camera(points[observations[0][0]], observations[0][1], sizes[names[0]], name=names[0],
                                    square_pixels=square_pixels)
            world = rebase_to_first_camera([cal1.camera])
            rms = [cal1.rms_px]
        for name, cam, r in zip(names, world, rms):
            cameras[name] = distortions[name].apply_to(cam)
            report["cameras"][name].update({
                "reprojection_rms_px": r, "fx_px": cam.fx, "fy_px": cam.fy, "cx_px": cam.cx, "cy_px": cam.cy,
                "source_position_mm": cam.source_position_mm.tolist(),
                "viewing_direction": cam.viewing_direction.tolist()})
            echo(f"{name}: calibrated: f = {cam.fx:.1f} x {cam.fy:.1f} px, principal point ({cam.cx:.1f}, "
                 f"{cam.cy:.1f}), source at ({', '.join(f'{v:.1f}' for v in cam.source_position_mm)}) mm; "
                 f"reprojection {r:.3f} px RMS")

    # -- write -----------------------------------------------------------------------------
    written = []
    for name in names:
        if multi:
            cal_path = out / f"{name}.txt"
        elif out.name.endswith(".distortion.json"):
            cal_path = None
        else:
            cal_path = out
        dist_path = out if cal_path is None else distortion_path_for(cal_path)
        final = distortions[name]
        cam = cameras.get(name)
        if cam is not None:
            # keep the Brown model fitted for the final K in the file
            from dataclasses import replace as _replace

            final = _replace(final, brown=cam.distortion, camera_K=cam.K)
            write_mayacam(cal_path, cam)
            written.append(str(cal_path))
        elif cal_path is not None:
            echo(f"{name}: no intrinsics known (give --intrinsics or --cube): {cal_path} not written")
        write_distortion(dist_path, final, name)
        written.append(str(dist_path))
        b = final.brown
        report["cameras"][name]["brown_conrady"] = None if b is None else [b.k1, b.k2, b.p1, b.p2, b.k3]
        report["cameras"][name]["files"] = [str(dist_path)] + ([str(cal_path)] if cam is not None else [])
        distortions[name] = final
    if study is not None:
        from .store import Study

        with Study.open(study, verify="quick") as st:
            for name in names:
                event = st.set_camera(name, cameras.get(name), distortion=distortions[name],
                                      source=f"fluorokin calibrate ({', '.join(Path(p).name for p in grid_images[name])})")
                echo(f"{name}: stored in study {study} (event #{event})")
        report["study"] = str(study)
    report["written"] = written
    echo("wrote " + ", ".join(written))
    return report


def cmd_calibrate(args) -> int:
    from .calibration import CalibrationFileError, parse_grid_spec

    spec = parse_grid_spec(args.grid)
    grid_images: dict = {}
    for name, path in _pairs(args.grid_images, "GRID_IMAGE", default_name=args.camera):
        grid_images.setdefault(name, []).append(path)
    cube_images = dict(_pairs(args.cube_image, "--cube-image"))
    inits = dict(_pairs(args.init, "--init"))
    refs = dict(_pairs(args.cube_ref, "--cube-ref"))
    if (cube_images or inits or refs) and not args.cube:
        raise CalibrationFileError("--cube-image, --init and --cube-ref need --cube SPEC (the calibration object)")
    if args.cube and not cube_images:
        raise CalibrationFileError("--cube needs one --cube-image CAM=IMAGE per camera")
    if args.degree < 1:
        raise CalibrationFileError(f"--degree must be at least 1, got {args.degree}")
    report = run_calibrate(grid_images, spec, Path(args.out), intrinsics=args.intrinsics, cube=args.cube,
                           cube_images=cube_images, inits=inits, refs=refs, method=args.method, degree=args.degree,
                           bead_radius_px=args.bead_radius, polarity=args.polarity, square_pixels=args.square_pixels,
                           study=args.study)
    if args.report:
        from .atomic import atomic_write_text

        atomic_write_text(Path(args.report), json.dumps(report, indent=1, default=float) + "\n")
        print(f"wrote {args.report}")
    return 0
