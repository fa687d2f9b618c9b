"""``fluorokin track``: track one or two bones through a study's frames and write JointTrack / Autoscoper poses.

::

    fluorokin track STUDY --out FILE [--session DIR] [--bones femur,tibia | --bone B]
        [--frames A-B] [--predict previous|velocity|spline] [--method auto|lm|cubic|pattern]
        [--starts single] [--seed-from-truth FRAMES] [--json REPORT] [--models true|mean]

STUDY
    A study folder (``fluorokin session new``: has ``study.sqlite``), a folder written by
    ``fluorokin synth``, or one of the real-data folders in ``../shared/data``
    (``jointtrack-kneel1``, ``jointtrack-subject0-biplane``). A folder that is not a study is
    imported into a session study first: ``--session DIR``, by default
    ``<FILE's folder>/<STUDY's name>.session``; an existing session there is reused (its
    seeds, accepted frames and earlier results are kept), so a second run re-tracks in it.
    The results are stored in the session (``optimised`` poses with cost, per-DOF
    uncertainty and review flags), one transaction per frame: Ctrl-C keeps every finished
    frame (and writes the report and a ``.tra`` of what finished).

Seeds
    By default the study's ``seed`` poses (every frame where each tracked bone has one);
    ``--seed-from-truth FRAMES`` (e.g. ``0`` or ``0,59`` or ``10-12``) seeds those frames with the
    study's ``reference`` poses instead: the synthetic truth of a ``fluorokin synth`` folder,
    the reference poses of the real-data folders (``poses/fem.jts`` / ``tib.jts`` of
    jointtrack-kneel1; the femur of jointtrack-subject0-biplane -- its tibia has none, track
    the femur alone there or use its JointTrack Auto seeds). Every frame is tracked from its
    nearest seed, forward and backward (see :mod:`recon.track`). With ``--frames A-B`` (re-register
    a range), the seeds inside the range plus the current poses of frames A-1 and B+1 (when
    they have one) start the tracking; A-1 and B+1 are not re-registered.

Optimiser (``--method``)
    ``auto`` / ``lm`` with :func:`recon.track.tracking_options` (one start, the in-plane stage,
    one 5 px stage; frames flagged not_converged / poor_fit are retried with the full
    schedule). ``pattern`` and ``cubic`` use the same schedule; on frames 19-21 of a 40-frame
    synthetic deep knee bend they took ~3 s and ~40 s of CPU per frame (two bones, loaded
    machine) and left rotations 3-10 deg off, against ~0.1 s and <= 2.4 deg for lm.

Predictors (``--predict``)
    ``previous`` (the previous frame's result), ``velocity`` (linear extrapolation of the last
    two), ``spline`` (a cubic spline through the seed poses between the first and last seed;
    needs two seeds).

Output (FILE's suffix picks the format)
    ``.tra`` (Autoscoper): one line per study frame, 16 values (row-major 4x4, model -> camera
    1) per tracked bone in ``--bones`` order, NaN for frames not tracked. ``.jts``
    (JointTrack ``JT_EULER_312``): one bone per file: ``--bone B`` writes FILE for B; with two
    tracked bones and no ``--bone``, one file per bone with the bone's name inserted before
    the suffix (``poses.jts`` -> ``poses_femur.jts``, ``poses_tibia.jts``). Rows are the tracked
    frames in order (all frames: row i = frame i). ``--json REPORT``: per frame ``status``
    (``tracked``, ``accepted`` (carried on, not re-registered), ``failed``, ``not_reached``),
    ``converged``, ``cost``, ``iterations``, ``seconds``, ``flags`` (reasons to review: the
    engine's and the sequence's), ``engine_flags``, ``sequence_flags`` (with ``sequence_details``),
    and per bone ``pose_jts`` and ``std_jts`` (1-sigma per DOF, mm / deg).

Bad input -- image and calibration sizes that disagree, a frame without usable edges, a
model entirely outside the view at its start -- stops with a one-line error naming the
frame and its file (exit 2); the frames finished before it stay in the session.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

__all__ = ["add_track_parser", "cmd_track", "open_or_import", "seeds_for_run", "report_json", "write_outputs"]

METHOD_CHOICES = ("auto", "lm", "cubic", "pattern")


def add_track_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "track", help="track one or two bones through a study's frames; write .jts / .tra poses",
        description="Register every frame of a study (a session, a `fluorokin synth` folder or the real-data "
                    "folders), each started from its neighbour, forward and backward from the seeded frames.",
    )
    p.add_argument("study", help="a study folder, a `fluorokin synth` folder, or ../shared/data/jointtrack-*")
    p.add_argument("--out", required=True, help="FILE.tra (Autoscoper, all bones) or FILE.jts (JointTrack, one bone)")
    p.add_argument("--session", help="session study to import a non-study folder into "
                                      "(default: <FILE's folder>/<STUDY name>.session; reused when it exists)")
    p.add_argument("--bones", help="comma-separated bones registered jointly (one or two; default femur,tibia)")
    p.add_argument("--bone", help="the one bone written to a .jts FILE (also tracked alone unless --bones says more)")
    p.add_argument("--frames", help="frames to (re-)register, e.g. 0-59 or 10-20,30 (default: all)")
    p.add_argument("--predict", choices=("previous", "velocity", "spline"), default="previous",
                   help="initial guess of each frame (default: %(default)s)")
    p.add_argument("--method", choices=METHOD_CHOICES, default="auto",
                   help="optimiser (default: %(default)s). The tracking preset is tuned for auto/lm; pattern and "
                        "cubic run through it but were 10-100x slower per frame and several degrees off on the "
                        "synthetic deep knee bend (the sequence flags mark such frames)")
    p.add_argument("--starts", default="single",
                   help="starts per frame: single (default: the prediction only), auto, mirror, or a number")
    p.add_argument("--contour", choices=("outer", "all"), default=None,
                   help="model outline only (implants; the engine's default) or with internal contours (bones)")
    p.add_argument("--seed-from-truth", "--seed-from-reference", dest="seed_from_truth", metavar="FRAMES",
                   help="seed these frames with the study's reference poses (synthetic truth, real-data references)")
    p.add_argument("--models", choices=("true", "mean"), default="true",
                   help="a synth folder's models: the subject's true meshes or the mean shape (default: %(default)s)")
    p.add_argument("--json", dest="json_out", metavar="REPORT", help="also write a JSON report with per-frame status")
    p.add_argument("--user", help="who is recorded in the session (default $FLUOROKIN_USER or the login name)")
    p.add_argument("--progress", action="store_true", help="print every finished frame on stderr")
    p.set_defaults(func=cmd_track)


# ---------------------------------------------------------------------------------------------
def _session_path(src: Path, out: Path, session) -> Path:
    if session:
        return Path(session)
    return out.resolve().parent / f"{src.resolve().name}.session"


def open_or_import(study_arg, out, session=None, *, user=None, models="true", echo=print):
    """The study to track: ``study_arg`` itself when it is a study, else its session (imported once)."""
    from .imports import create_study_from_folder, detect_folder
    from .store import DB_NAME, Study, StudyError

    src = Path(study_arg)
    if not src.exists():
        raise StudyError(f"{src}: no such study or folder")
    if (src / DB_NAME).is_file():
        return Study.open(src, user=user, verify="quick")
    layout = detect_folder(src)          # a clear error for folders we do not know
    folder = _session_path(src, Path(out), session)
    if (folder / DB_NAME).is_file():
        echo(f"reusing the session {folder} (imported from {src} earlier)")
        return Study.open(folder, user=user, verify="quick")
    echo(f"importing {src} ({layout}) into the session {folder}")
    return create_study_from_folder(src, folder, user=user, models=models)


def seeds_for_run(study, bones, frames, seed_from_truth=None) -> dict:
    """The seeds of a run (see the module notes): ``{frame: {bone: Pose}}``."""
    from .store import StudyError, parse_frame_ranges
    from .tracking import study_seeds

    n = study.n_frames
    if seed_from_truth:
        wanted = parse_frame_ranges(seed_from_truth, n)
        seeds = {}
        for f in wanted:
            poses = {}
            for b in bones:
                rec = study.pose(f, b, "reference")
                if rec is None:
                    raise StudyError(f"--seed-from-truth: frame {f} has no reference pose of {b} in {study.folder}")
                poses[b] = rec.pose
            seeds[f] = poses
        return seeds
    seeds = study_seeds(study, bones)
    if frames is not None and len(frames) < n:
        inside = {f: s for f, s in seeds.items() if f in set(frames)}
        for edge in (frames[0] - 1, frames[-1] + 1):
            if 0 <= edge < n and edge not in frames:
                recs = {b: study.pose(edge, b) for b in bones}
                if all(r is not None for r in recs.values()):
                    inside[edge] = {b: r.pose for b, r in recs.items()}
        seeds = inside
    if not seeds:
        where = f" in frames {frames[0]}-{frames[-1]} or next to them" if frames is not None and len(frames) < n else ""
        raise StudyError(f"{study.folder}: no seed pose of {' and '.join(bones)}{where}; give --seed-from-truth "
                         "FRAMES, or seed a frame (viewer, `fluorokin session import-poses --kind seed`)")
    return seeds


def _bones(args, study) -> list[str]:
    from .store import StudyError
    from .tracking import default_bones

    if args.bones:
        bones = [b.strip() for b in args.bones.split(",") if b.strip()]
    elif args.bone:
        bones = [args.bone]
    else:
        bones = default_bones(study)
    have = study.bones()
    for b in bones + ([args.bone] if args.bone else []):
        if b not in have:
            raise StudyError(f"{study.folder}: no bone {b!r} (bones: {', '.join(have) or 'none'})")
    if args.bone and args.bone not in bones:
        raise StudyError(f"--bone {args.bone} is not one of the tracked --bones {','.join(bones)}")
    if not 1 <= len(bones) <= 2:
        raise StudyError(f"--bones: track one or two bones at a time, got {len(bones)}")
    return bones


def _jts_paths(out: Path, bones, bone=None) -> dict:
    if bone is not None:
        return {bone: out}
    if len(bones) == 1:
        return {bones[0]: out}
    return {b: out.with_name(f"{out.stem}_{b}{out.suffix}") for b in bones}


def write_outputs(study, out: Path, bones, frames, bone=None, *, partial: bool = False) -> list[str]:
    """Write FILE (.tra: every study frame; .jts: the tracked frames per bone); returns the paths written."""
    from .exports import export_jts, export_tra

    suffix = out.suffix.lower()
    if suffix == ".tra":
        export_tra(study, out, bones=bones, accepted_only=False, frames=frames)
        return [str(out)]
    if partial:
        return []
    written = []
    for b, path in _jts_paths(out, bones, bone).items():
        export_jts(study, path, bone=b, frames=frames, accepted_only=False)
        written.append(str(path))
    return written


def report_json(study, run, *, source, outputs, options) -> dict:
    """The ``--json`` report of a :class:`sessions.tracking.TrackRun`."""
    numbers = [int(v) for v in study.frame_numbers()]
    seq = run.sequence
    per_frame = []
    for f in run.frames:
        entry = {"frame": f, "frame_number": numbers[f] if f < len(numbers) else f}
        if f in run.results:
            r = run.results[f]
            entry.update({
                "status": "tracked", "converged": bool(r.converged), "cost": float(r.cost),
                "iterations": int(r.iterations), "seconds": round(float(r.seconds), 4),
                "flags": run.review_flags(f), "engine_flags": list(r.flags),
                "sequence_flags": list(seq.flags.get(f, [])) if seq else [],
                "sequence_details": list(seq.details.get(f, [])) if seq else [],
                "bones": {b: {"pose_jts": [float(v) for v in r.poses[b].as_jt_euler312()],
                              "std_jts": r.std_jts.get(b, {})} for b in run.bones if b in r.poses},
            })
        elif f in run.skipped:
            entry["status"] = "accepted"
        elif run.error_frame == f:
            entry.update({"status": "failed", "error": run.error})
        else:
            entry["status"] = "not_reached"
        per_frame.append(entry)
    return {
        "format": "fluorokin-track", "version": 1,
        "source": str(source), "session": str(study.folder), "bones": list(run.bones),
        "pose_convention": "JT_EULER_312: x, y, z (mm), z_rot, x_rot, y_rot (deg), R = Rz Rx Ry, model -> camera 1",
        "predict": run.predict, "method": options.method, "starts": str(options.starts),
        "truncations_px": list(options.truncations_px) if options.truncations_px else None,
        "seeds": {str(f): {b: [float(v) for v in p.as_jt_euler312()] for b, p in s.items()}
                  for f, s in sorted(run.seeds.items())},
        "frames_asked": len(run.frames), "frames_tracked": len(run.results),
        "frames_flagged": sum(1 for f in run.results if run.review_flags(f)),
        "cancelled": bool(run.cancelled), "error": run.error, "seconds": round(float(run.seconds), 3),
        "median_frame_seconds": (round(float(sorted(r.seconds for r in run.results.values())[len(run.results) // 2]), 4)
                                 if run.results else None),
        "sequence_flag_settings": seq.thresholds if seq else None,
        "outputs": outputs,
        "per_frame": per_frame,
    }


# ---------------------------------------------------------------------------------------------
def cmd_track(args) -> int:
    from recon.progress import CancelToken
    from recon.track import tracking_options

    from .atomic import atomic_write_text
    from .store import StudyError, parse_frame_ranges
    from .tracking import track_study

    out = Path(args.out)
    if out.suffix.lower() not in (".tra", ".jts"):
        raise StudyError(f"--out {out}: the suffix picks the format: .tra (Autoscoper) or .jts (JointTrack)")
    echo = lambda text: print(text, file=sys.stderr)  # noqa: E731
    study = open_or_import(args.study, out, args.session, user=args.user, models=args.models, echo=echo)
    with study:
        bones = _bones(args, study)
        frames = parse_frame_ranges(args.frames, study.n_frames) if args.frames else list(range(study.n_frames))
        seeds = seeds_for_run(study, bones, frames if args.frames else None, args.seed_from_truth)
        try:
            n_starts = int(args.starts)
        except (TypeError, ValueError):
            n_starts = None
        extra = {"method": args.method, "starts": n_starts if n_starts is not None else args.starts}
        if args.contour:
            extra["contour"] = args.contour
        options = tracking_options(**extra)
        cancel = CancelToken()
        box: dict = {}
        bar = _Bar(len(frames), verbose=args.progress)

        finished = threading.Event()

        def work():
            try:
                box["run"] = track_study(study, bones=bones, frames=frames, seeds=seeds, predict=args.predict,
                                         options=options, source=f"fluorokin track ({args.predict})",
                                         on_frame=bar.frame, cancel=cancel)
            except BaseException as exc:  # handed to the main thread
                box["error"] = exc
            finally:
                finished.set()

        # the registration runs in a worker so that Ctrl-C in the main thread can cancel it cleanly
        # (waiting on an Event: an interrupted Thread.join can leave is_alive() wrong before Python 3.13)
        worker = threading.Thread(target=work, name="fluorokin-track", daemon=True)
        worker.start()
        interrupted = False
        while not finished.is_set():
            try:
                finished.wait(0.2)
            except KeyboardInterrupt:
                interrupted = True
                cancel.cancel()
                echo("fluorokin track: interrupted; stopping after the current iteration (finished frames are kept)")
        worker.join()
        bar.close()
        error = box.get("error")
        run = box.get("run") if error is None else getattr(error, "run", None)
        if error is not None and run is None:
            raise error
        partial = run.cancelled or error is not None
        outputs = [] if error is not None else write_outputs(
            study, out, bones, sorted(set(run.results) | set(run.skipped)) if partial else frames, args.bone,
            partial=partial)
        if args.json_out:
            atomic_write_text(args.json_out, json.dumps(
                report_json(study, run, source=args.study, outputs=outputs, options=options), indent=1,
                allow_nan=False) + "\n")
        if error is not None:
            raise error
        flagged = sorted(f for f in run.results if run.review_flags(f))
        med = sorted(r.seconds for r in run.results.values())
        summary = (f"tracked {len(run.results)} of {len(frames)} frame(s) of {', '.join(bones)} in {run.seconds:.1f} s "
                   f"(median {1e3 * med[len(med) // 2]:.0f} ms per frame) from seed frame(s) "
                   f"{', '.join(str(f) for f in sorted(seeds))}; stored in {study.folder}")
        print(summary + (f"; wrote {', '.join(outputs)}" if outputs else ""))
        if flagged:
            print(f"fluorokin track: warning: {len(flagged)} frame(s) flagged for review: "
                  + ", ".join(f"{f} ({', '.join(run.review_flags(f))})" for f in flagged[:20])
                  + (" ..." if len(flagged) > 20 else ""), file=sys.stderr)
        if run.cancelled or interrupted:
            print(f"fluorokin track: interrupted: {len(run.results)} finished frame(s) kept in {study.folder}"
                  + ("" if outputs else " (a .jts cannot hold the gaps: export later or re-run)"), file=sys.stderr)
            return 130
    return 0


class _Bar:
    """A tqdm bar over the frames on stderr (only on a terminal), or a line per frame with --progress."""

    def __init__(self, total: int, verbose: bool = False):
        from tqdm import tqdm

        self.verbose = verbose
        self.t0 = time.perf_counter()
        self.bar = tqdm(total=total, desc="tracking", unit="frame", file=sys.stderr, leave=False,
                        disable=not sys.stderr.isatty())

    def frame(self, frame: int, result) -> None:
        self.bar.update(1)
        if self.verbose:
            flags = ", ".join(result.flags)
            print(f"  frame {frame:5d}  cost {result.cost:.4g}  {result.iterations:3d} it  "
                  f"{1e3 * result.seconds:6.0f} ms" + (f"  [{flags}]" if flags else ""), file=sys.stderr)

    def close(self) -> None:
        self.bar.close()
