"""``fluorokin session ...``: create a study, import poses, accept frames, inspect, export, undo/redo.

Registered on the main parser by :func:`add_session_parser`. Every error is a
``ValueError`` subclass (:class:`sessions.store.StudyError` and friends), which the main
CLI prints as one line with exit status 2.
"""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["add_session_parser"]


def _pairs(values, option: str) -> dict:
    from .store import StudyError

    out = {}
    for text in values or []:
        if "=" not in text:
            raise StudyError(f"{option} {text!r}: expected NAME=VALUE")
        key, value = text.split("=", 1)
        key, value = key.strip(), value.strip()
        if not key or not value:
            raise StudyError(f"{option} {text!r}: expected NAME=VALUE")
        if key in out:
            raise StudyError(f"{option}: {key!r} given twice")
        out[key] = value
    return out


def _open(args, verify: str = "full", strict: bool = True):
    from .store import Study

    return Study.open(Path(args.study), user=args.user, verify=verify, strict=strict)


def cmd_new(args) -> int:
    from .imports import create_study, create_study_from_folder
    from .store import StudyError

    if args.source:
        if args.camera or args.calibration or args.model:
            raise StudyError("--from builds the whole study; do not combine it with --camera/--calibration/--model")
        study = create_study_from_folder(Path(args.source), Path(args.study), user=args.user, side=args.side,
                                         models=args.models)
    else:
        cameras = _pairs(args.camera, "--camera")
        study = create_study(Path(args.study), cameras, _pairs(args.calibration, "--calibration"),
                             _pairs(args.model, "--model"), side=args.side or "right", acs=_pairs(args.acs, "--acs"),
                             user=args.user)
    with study:
        s = study.summary()
        print(f"created study {args.study}: {s['frames']} frame(s), cameras {', '.join(c['name'] for c in s['cameras'])}, "
              f"bones {', '.join(b['bone'] for b in s['bones']) or 'none'} ({s['side']} knee)")
    return 0


def cmd_import_poses(args) -> int:
    from .imports import import_poses

    with _open(args) as study:
        r = import_poses(study, args.bone, Path(args.file), args.camera, kind=args.kind, rows=args.rows,
                         convention=args.convention, tra_column=args.column)
        from .store import _ranges

        print(f"imported {len(r['frames'])} {args.kind} pose(s) of {args.bone} from {args.file} "
              f"(frames {_ranges(r['frames'])}; rows by {r['rows']}"
              + (f"; {r['skipped']} empty row(s) skipped" if r["skipped"] else "") + f"); event #{r['event']}")
    return 0


def cmd_accept(args) -> int:
    from .store import _ranges, parse_frame_ranges

    with _open(args, verify="quick") as study:
        frames = parse_frame_ranges(args.frames, study.n_frames)
        event = study.accept(frames, args.bone, accept=not args.reject)
        verb = "un-accepted" if args.reject else "accepted"
        print(f"{verb} {args.bone} frame(s) {_ranges(frames)} as {study.user}; event #{event}")
    return 0


def cmd_info(args) -> int:
    with _open(args, verify="full", strict=False) as study:
        s = study.summary()
        history = study.history(limit=args.history) if args.history else []
        if args.json:
            s["history"] = [{"id": e.id, "at": e.at, "who": e.who, "kind": e.kind, "action": e.action,
                             "summary": e.summary, "ref": e.ref, "state": e.state} for e in history]
            print(json.dumps(s, indent=2))
            return 0
        print(f"{s['study']}: {s['name']!r}, {s['side']} knee, schema v{s['schema_version']}, revision {s['revision']}")
        print(f"  frames: {s['frames']} (numbers {s['frame_numbers']})")
        for c in s["cameras"]:
            print(f"  camera {c['name']}: {c['frames']} frames {c['image_size'][0]}x{c['image_size'][1]}, "
                  f"{c['calibration_format']} ({c['calibration']}), poses in its {c['pose_frame']} frame")
        for b in s["bones"]:
            print(f"  bone {b['bone']}: {b['model']} ({b['kind']}, {b['vertices']} vertices, ACS {b['acs']}); "
                  f"seeded {b['seeded']}, optimised {b['optimised']}, accepted {b['accepted']}, "
                  f"flagged {b['flagged']}, reference {b['reference']}")
        print(f"  contours {s['contours']}, notes {s['notes']}, shape results {s['shape_results']}, "
              f"meshes {s['meshes']}; {s['events']} events (undo {'yes' if s['can_undo'] else 'no'}, "
              f"redo {'yes' if s['can_redo'] else 'no'})")
        if s["problems"]:
            print(f"  FILE PROBLEMS ({len(s['problems'])}):")
            for p in s["problems"][:20]:
                print(f"    {p}")
        else:
            print("  files: all present, sha256 verified")
        if history:
            print("  history (newest first):")
            for e in history:
                state = f" [{e.state}]" if e.state == "undone" else ""
                print(f"    #{e.id} {e.at} {e.who} {e.kind}: {e.summary}{state}")
    return 0


def cmd_export(args) -> int:
    from .exports import export, export_mesh
    from .store import StudyError, parse_frame_ranges

    with _open(args) as study:
        frames = parse_frame_ranges(args.frames, study.n_frames) if args.frames else None
        if args.format in ("ply", "vtk"):
            if Path(args.out).suffix.lower() != "." + args.format:
                raise StudyError(f"--out {args.out}: a {args.format} export must end in .{args.format}")
            r = export_mesh(study, Path(args.out), bone=args.bone, mesh_id=args.mesh, reference=args.reference)
            extra = (f"; distance to {args.reference}: mean {r['distance_mean_mm']:.3f} mm, "
                     f"max {r['distance_max_mm']:.3f} mm") if args.reference else ""
            print(f"wrote {args.out}: {args.bone or 'mesh #' + str(args.mesh)} ({r['vertices']} vertices){extra}")
            return 0
        r = export(study, args.format, Path(args.out), accepted_only=not args.all, kind=args.kind, frames=frames,
                   bone=args.bone, smoothing_sigma_frames=args.smooth)
        what = ", ".join(f"{k} {v}" for k, v in r.items())
        print(f"wrote {args.out} ({args.format}; {'all posed' if args.all else 'accepted'} frames): {what}")
    return 0


def cmd_undo(args) -> int:
    with _open(args, verify="quick") as study:
        event = study.redo() if args.redo else study.undo()
        verb = "redid" if args.redo else "undid"
        if event is None:
            print(f"nothing to {'redo' if args.redo else 'undo'} in {args.study}")
            return 0
        print(f"{verb} event #{event.id} ({event.summary}; by {event.who} at {event.at})")
    return 0


def cmd_history(args) -> int:
    args.history = args.limit
    args.json = getattr(args, "json", False)
    with _open(args, verify="none") as study:
        for e in study.history(limit=args.limit):
            state = f" [{e.state}]" if e.state == "undone" else ""
            print(f"#{e.id} {e.at} {e.who} {e.kind} {e.action}: {e.summary}{state}")
    return 0


def add_session_parser(subparsers) -> None:
    """Register ``session`` and its sub-commands on the main ``fluorokin`` parser."""
    from .imports import POSE_CONVENTIONS

    p = subparsers.add_parser("session", help="studies: create, import poses, accept, inspect, export, undo",
                              description="A study is a folder with a crash-safe SQLite store (see sessions.store).")
    sub = p.add_subparsers(dest="session_command", metavar="SUBCOMMAND")
    sub.required = True

    def common(q):
        q.add_argument("study", help="study folder")
        q.add_argument("--user", help="who is making the change (default: $FLUOROKIN_USER or the login name)")

    q = sub.add_parser("new", help="create a study from frames, calibrations and models (or from a known folder)")
    common(q)
    q.add_argument("--camera", action="append", metavar="NAME=FRAMES",
                   help="frames of a camera: a folder of images, a multi-page TIFF or a video (repeat; the first is camera 1)")
    q.add_argument("--calibration", action="append", metavar="NAME=CAL", help="JT_INTCALIB or MayaCam 2.0, per camera")
    q.add_argument("--model", action="append", metavar="BONE=MESH_OR_SSM",
                   help="STL/PLY/OBJ mesh, or ssm:BONE[:SUBJECT] (e.g. ssm:femur, ssm:tibia:12)")
    q.add_argument("--acs", action="append", metavar="BONE=SPEC",
                   help="anatomical frame: auto, ssm-landmarks, principal-axes[:ORIGIN], model-axes[:+x+y+z], "
                        "landmarks:FILE.json, none")
    q.add_argument("--side", choices=["right", "left"], help="which knee (default right)")
    q.add_argument("--from", dest="source", metavar="DIR",
                   help="build from a `fluorokin synth` folder or the jointtrack-kneel1 / -subject0-biplane layouts")
    q.add_argument("--models", choices=["true", "mean"], default="true", help="with --from a synth folder: which meshes")
    q.set_defaults(func=cmd_new)

    q = sub.add_parser("import-poses", help="import one bone's poses (.jts, .jtak, .tra, fluorokin .csv/.json)")
    common(q)
    q.add_argument("file")
    q.add_argument("--bone", required=True)
    q.add_argument("--camera", help="the camera whose frame the poses are in (default: camera 1)")
    q.add_argument("--kind", choices=["seed", "optimised", "reference"], default="seed")
    q.add_argument("--rows", choices=["auto", "index", "number"], default="auto",
                   help="row i = study frame i (index) or frame number i (number)")
    q.add_argument("--convention", choices=POSE_CONVENTIONS, default="jt")
    q.add_argument("--column", type=int, help=".tra: which bone column (0-based)")
    q.set_defaults(func=cmd_import_poses)

    q = sub.add_parser("accept", help="accept (or --reject) frames of a bone")
    common(q)
    q.add_argument("--bone", required=True)
    q.add_argument("--frames", required=True, help="e.g. 0-10,12 or all")
    q.add_argument("--reject", action="store_true", help="un-accept instead")
    q.set_defaults(func=cmd_accept)

    q = sub.add_parser("info", help="what a study holds; file hashes verified")
    common(q)
    q.add_argument("--json", action="store_true")
    q.add_argument("--history", type=int, default=10, metavar="N", help="show the last N events (0: none)")
    q.set_defaults(func=cmd_info)

    q = sub.add_parser("export", help="export accepted poses and knee kinematics (or a mesh)")
    common(q)
    q.add_argument("--format", required=True, choices=["csv", "tra", "jts", "json", "ply", "vtk"])
    q.add_argument("--out", required=True)
    q.add_argument("--bone", help="jts: the bone; tra: only this bone; ply/vtk: the bone's model")
    q.add_argument("--all", action="store_true", help="every posed frame, not only accepted ones")
    q.add_argument("--kind", choices=["seed", "optimised", "reference"], help="with --all: this kind of pose")
    q.add_argument("--frames", help="only these study frames, e.g. 0-10,12")
    q.add_argument("--smooth", type=float, metavar="SIGMA",
                   help="smooth the knee kinematics (Gaussian, SIGMA frames); marked as smoothed in the export")
    q.add_argument("--mesh", type=int, help="ply/vtk: a reconstructed mesh id instead of the model")
    q.add_argument("--reference", help="ply/vtk: add distance_mm to this mesh file, bone, or 'truth'")
    q.set_defaults(func=cmd_export)

    q = sub.add_parser("undo", help="undo the latest change (or --redo)")
    common(q)
    q.add_argument("--redo", action="store_true", help="redo the latest undone change instead")
    q.set_defaults(func=cmd_undo)

    q = sub.add_parser("redo", help="redo the latest undone change")
    common(q)
    q.set_defaults(func=cmd_undo, redo=True)

    q = sub.add_parser("history", help="the audit view: every change, who, when")
    common(q)
    q.add_argument("--limit", type=int, default=50)
    q.set_defaults(func=cmd_history)
