"""The ``fluorokin`` command line: one entry point over the engine, the study files and the viewer.

Each sub-command is a small function that parses files through :mod:`sessions` and
computes through :mod:`recon`; heavy imports happen inside the command so that
``fluorokin --help`` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

__all__ = ["main", "build_parser", "parse_pose"]

_POSE_OPTIONS = ("--pose", "--init")


class CommandError(Exception):
    """A user error the command reports in one line (exit code 2)."""


def parse_pose(text: str):
    """``x,y,z,zrot,xrot,yrot`` (mm, deg, JointTrack JT_EULER_312) -> :class:`recon.Pose`."""
    from sessions.pose_files import parse_jt_euler312

    return parse_jt_euler312(text, "--pose")


def _join_negative_pose_values(argv: list[str]) -> list[str]:
    # "--pose -18.5,19.6,..." would be read by argparse as an unknown option.
    out, i = [], 0
    while i < len(argv):
        if argv[i] in _POSE_OPTIONS and i + 1 < len(argv) and argv[i + 1].startswith("-") and "," in argv[i + 1]:
            out.append(f"{argv[i]}={argv[i + 1]}")
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


# -- commands -------------------------------------------------------------------


def cmd_info(args) -> int:
    from sessions.info import describe_file

    info = describe_file(Path(args.file))
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"{args.file}:")
        for key, value in info.items():
            if isinstance(value, float):
                value = f"{value:.6g}"
            elif isinstance(value, list):
                value = ", ".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in value)
            print(f"  {key.replace('_', ' ')}: {value}")
    return 0


def _camera_for_image(calibration: Path, image_shape) -> "object":
    from recon.camera import rebase_to_first_camera
    from sessions.calibration import read_calibration

    height, width = image_shape[:2]
    camera = read_calibration(calibration, image_size=(width, height))
    # Poses given on the command line are model -> this camera's frame.
    return rebase_to_first_camera([camera])[0]


def cmd_overlay(args) -> int:
    from recon.overlay import draw_overlay
    from recon.render import silhouette_mask
    from sessions.images import read_image, write_image
    from sessions.models import load_mesh

    if len(args.model) != len(args.pose):
        raise CommandError(f"give one --pose per --model (got {len(args.model)} models and {len(args.pose)} poses)")
    image = read_image(args.image)
    camera = _camera_for_image(Path(args.calibration), image.shape)
    models = []
    for index, (model_path, pose_text) in enumerate(zip(args.model, args.pose)):
        mesh = load_mesh(model_path)
        bone = _bone_name(Path(model_path), index)
        models.append((bone, mesh, parse_pose(pose_text)))
    rgb = draw_overlay(image, camera, models, thickness_px=args.line_width)
    write_image(args.out, rgb)
    print(f"wrote {args.out}: {len(models)} model contour(s) over {image.shape[1]}x{image.shape[0]} frame {args.image}")
    if args.mask_out:
        import numpy as np

        mask = np.zeros(image.shape[:2], dtype=bool)
        for _, mesh, pose in models:
            mask |= silhouette_mask(mesh, pose, camera)
        write_image(args.mask_out, mask.astype(np.uint8) * 255)
        print(f"wrote {args.mask_out}: filled silhouette mask, {int(mask.sum())} pixels")
    return 0


def _bone_name(path: Path, index: int) -> str:
    stem = path.stem.lower()
    for bone in ("femur", "tibia", "fibula", "patella"):
        if bone in stem or bone[:3] in stem.split("_"):
            return bone
    return ["femur", "tibia"][index] if index < 2 else f"model{index}"


def cmd_synth(args) -> int:
    from sessions.synth_study import write_synth_study

    subject = args.subject if args.subject == "mean" else _int_arg("--subject", args.subject)
    with _progress(f"synthesising {args.frames} frame(s)", args.frames * args.views) as step:
        out = write_synth_study(
            Path(args.out), subject=subject, motion=args.motion, frames=args.frames, views=args.views,
            flat=args.flat, seed=args.seed, image_format=args.format, width=args.width, height=args.height,
            progress=step, beads=args.beads, distortion_k1=args.distortion_k1,
        )
    print(f"wrote study {out}: subject {subject}, motion {args.motion}, {args.frames} frame(s), "
          f"{args.views} view(s){' flat-shaded' if args.flat else ''}; truth in {out / 'truth.json'}")
    return 0


def _int_arg(name: str, text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise CommandError(f"{name} must be an integer subject index or 'mean', got {text!r}") from None


def cmd_bench(args) -> int:
    from sessions import bench

    if args.runs is None:
        args.runs = 5 if args.what == "viewer" else 20
    if args.runs < 1:
        raise CommandError(f"--runs must be at least 1, got {args.runs}")
    if args.out and (Path(args.out).is_dir() or not Path(args.out).resolve().parent.is_dir()):
        # checked before the run: a benchmark can take an hour, and its report must have somewhere to go
        raise CommandError(f"--out {args.out}: give the report's file name (e.g. bench-{args.what}.json) "
                           "in an existing folder, not a folder")

    if args.what == "render":
        report, table = bench.bench_render(runs=args.runs), bench.format_table
    elif args.what == "markers":  # calibration and marker-based registration (issue 7)
        from sessions import bench_markers

        report, table = bench_markers.bench_markers(runs=args.runs), bench_markers.format_table
    elif args.what == "shape":  # the 3-D parts: shape models and template deformation
        from sessions import bench_shape

        parts = tuple(p.strip() for p in (args.parts or "3d,table1").split(",") if p.strip())
        report = bench_shape.bench_shape_models(runs=args.runs, parts=parts, table1_subjects=args.subjects,
                                                table1_frames=args.frames, timing_frames=args.track_frames,
                                                table1_views=tuple(int(v) for v in (args.views or "1,2").split(",")),
                                                echo=lambda text: print(text, file=sys.stderr, flush=True))
        table = bench_shape.format_table
    elif args.what == "viewer":  # gizmo -> overlay latency, streaming rate, cancel latency (issue 6)
        from viewer import bench_viewer

        report, table = bench_viewer.bench_viewer(runs=args.runs, client=args.client), bench_viewer.format_table
    elif args.what == "pose":  # registration accuracy, edge bias and tracking speed (issue 3 items 6-7)
        from sessions import bench_pose

        report = bench_pose.bench_pose(images=args.images, sets=args.sets, methods=args.methods, views=args.views,
                                       runs=args.runs, track_frames=args.track_frames, slow_images=args.slow_images,
                                       calibration_images=args.calibration_images, register=args.register,
                                       independent_bones=args.independent_bones, edge_bias=not args.no_edge_bias,
                                       echo=lambda text: print(text, file=sys.stderr, flush=True))
        table = bench_pose.format_table
    elif args.what == "energy":  # the scalar energies: hybrid (KPCA paper) vs DRR NCC vs edge (issue 3 item 1)
        from sessions import bench_energy

        if args.starts < 1:
            raise CommandError(f"--starts must be at least 1, got {args.starts}")
        if args.width < 32 or args.height < 32:
            raise CommandError(f"--width and --height must be at least 32 px, got {args.width}x{args.height}")

        report = bench_energy.bench_energy(runs=args.runs, starts=args.starts, width=args.width, height=args.height)
        table = bench_energy.format_table
    else:  # "session": argparse restricts the choices
        from sessions import bench_session

        report, table = bench_session.bench_session(runs=args.runs), bench_session.format_table
    print(table(report))
    out = Path(args.out or f"bench-{args.what}.json")
    bench.write_report(report, out)
    print(f"wrote {out}")
    if args.what == "pose":  # the markdown table next to the JSON
        from sessions.atomic import atomic_write_text

        atomic_write_text(out.with_suffix(".md"), table(report) + "\n")
        print(f"wrote {out.with_suffix('.md')}")
    return 0


def cmd_demo(args) -> int:
    if args.terminal:
        from sessions.demo import run_terminal_demo

        return run_terminal_demo(Path(args.out), frames=args.frames, echo=print)
    from viewer.demo_study import build_demo_study
    from viewer.view_cmd import serve

    study = build_demo_study(Path(args.out), frames=args.frames, fresh=args.fresh, echo=print)
    return serve(study, host=args.host, port=args.port, run_for_s=args.run_for)


class _progress:
    """A tqdm bar on stderr, driven by ``step(done, total)`` callbacks."""

    def __init__(self, label: str, total: int):
        self.label, self.total = label, total

    def __enter__(self):
        from tqdm import tqdm

        self.bar = tqdm(total=self.total, desc=self.label, unit="img", file=sys.stderr, leave=False,
                        disable=not sys.stderr.isatty())

        def step(done: int, total: int | None = None):
            if total is not None and total != self.bar.total:
                self.bar.total = total
            self.bar.n = done
            self.bar.refresh()

        return step

    def __exit__(self, *exc):
        self.bar.close()
        return False


# -- parser -----------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fluorokin",
        description="Knee kinematics and bone reconstruction from fluoroscopy.",
        epilog="Poses are JointTrack JT_EULER_312: x,y,z (mm), z_rot,x_rot,y_rot (deg), model -> camera 1.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True

    p = sub.add_parser("demo", help="run the built-in demo study (synthesised from the bone population)")
    p.add_argument("--out", default="fluorokin-demo", help="folder for the demo study (default: %(default)s)")
    from viewer.demo_study import DEMO_FRAMES
    p.add_argument("--frames", type=int, default=DEMO_FRAMES, help="frames in the demo sequence (default: %(default)s)")
    from viewer.view_cmd import add_demo_arguments
    add_demo_arguments(p)
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("synth", help="write a synthetic fluoroscopy study folder with its ground truth")
    p.add_argument("--subject", default="0", help="training subject 0-326 of the bone population, or 'mean'")
    p.add_argument("--motion", choices=["dkb", "stair", "random"], default="dkb")
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--views", type=int, choices=[1, 2], default=1)
    p.add_argument("--out", required=True, help="study folder to write")
    p.add_argument("--flat", action="store_true", help="flat-shaded silhouettes with sharp edges (Fregly image set 3)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--format", choices=["tif", "png"], default="tif", help="frame file type")
    p.add_argument("--width", type=int, default=640)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--beads", action="store_true", help="add a steel bead grid in front of each detector")
    p.add_argument("--distortion-k1", type=float, default=None,
                   help="image-intensifier pincushion k1 (> 0); the truth keeps the coefficients")
    p.set_defaults(func=cmd_synth)

    p = sub.add_parser("info", help="what fluorokin reads from a model, calibration, image or pose file")
    p.add_argument("file")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("overlay", help="draw projected model edges over a frame")
    p.add_argument("image")
    p.add_argument("--calibration", required=True, help="JT_INTCALIB or MayaCam 2.0 (detected from content)")
    p.add_argument("--model", action="append", required=True, help="STL/PLY/OBJ model (repeat for several)")
    p.add_argument("--pose", action="append", required=True, help="x,y,z,zrot,xrot,yrot, model -> camera 1 (repeat per model)")
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--mask-out", help="also write the filled silhouette mask (PNG, image size)")
    p.add_argument("--line-width", type=int, default=1)
    p.set_defaults(func=cmd_overlay)

    p = sub.add_parser("bench", help="benchmarks: a readable table and a JSON report")
    p.add_argument("what", choices=["render", "session", "shape", "markers", "viewer", "pose", "energy"])
    p.add_argument("--runs", type=int, default=None, help="repetitions (default: 20; viewer: 5)")
    p.add_argument("--client", choices=["auto", "chromium", "none"], default="auto",
                   help="viewer: a headless Chromium tab receives the updates (auto: when installed)")
    p.add_argument("--images", type=int, default=30, help="pose: images per set (default 30)")
    p.add_argument("--sets", help="pose: image sets, e.g. 1,2,3 (default all)")
    p.add_argument("--methods", help="pose: optimisers, e.g. lm,pattern (default all)")
    p.add_argument("--views", help="pose, shape: 1, 2 or 1,2 (default 1,2)")
    p.add_argument("--track-frames", type=int, default=120,
                   help="pose, shape: frames of the tracked (pose) / reconstructed (shape) deep knee bend timed (0: skip)")
    p.add_argument("--slow-images", type=int, default=3,
                   help="pose: images per set for optimisers other than lm/auto (default 3)")
    p.add_argument("--calibration-images", type=int, default=10,
                   help="pose: images per modality for the edge-offset calibration (default 10)")
    p.add_argument("--register", choices=("knee", "bones"), default="knee",
                   help="pose: register femur and tibia together (knee, default) or each alone (bones, Fregly's way)")
    p.add_argument("--no-edge-bias", action="store_true",
                   help="pose: skip the edge-bias before/after section (item 6)")
    p.add_argument("--independent-bones", action="store_true",
                   help="pose: random poses per bone (default: the knee moves as one rigid body, as Fregly's sets 2-3)")
    p.add_argument("--subjects", type=int, default=5, help="shape: held-out subjects in Table 1 (default 5)")
    p.add_argument("--frames", type=int, default=60, help="shape: frames per Table 1 sequence (default 60)")
    p.add_argument("--parts", help="shape: 3d and/or table1 (default both)")
    p.add_argument("--starts", type=int, default=5, help="energy: perturbed starts per energy (default 5)")
    p.add_argument("--width", type=int, default=640, help="energy: synthetic frame width (default 640)")
    p.add_argument("--height", type=int, default=480, help="energy: synthetic frame height (default 480)")
    p.add_argument("--out", help="JSON report path (default: bench-WHAT.json)")
    p.set_defaults(func=cmd_bench)
    from sessions.session_cli import add_session_parser
    add_session_parser(sub)
    from viewer.view_cmd import add_view_parser
    add_view_parser(sub)
    from sessions.register_cmd import add_register_parser
    add_register_parser(sub)
    from sessions.reconstruct_cmd import add_reconstruct_parser
    add_reconstruct_parser(sub)
    from sessions.calibrate_cmd import add_calibrate_parser
    add_calibrate_parser(sub)
    from sessions.track_cmd import add_track_parser
    add_track_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = _join_negative_pose_values(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    args = parser.parse_args(argv)
    from recon.mesh import MeshError

    try:
        return int(args.func(args) or 0)
    except (CommandError, MeshError, ValueError, FileNotFoundError) as exc:
        print(f"fluorokin {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"fluorokin {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
