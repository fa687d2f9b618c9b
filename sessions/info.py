"""``fluorokin info``: recognise a file by its content and say what fluorokin reads from it."""

from __future__ import annotations

from pathlib import Path

from .images import IMAGE_SUFFIXES, image_info

__all__ = ["describe_file"]

MESH_SUFFIXES = (".stl", ".ply", ".obj", ".off")


def describe_file(path: Path) -> dict:
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file")
    if path.is_dir():
        return _describe_folder(path)
    suffix = path.suffix.lower()
    if suffix in MESH_SUFFIXES:
        from .models import mesh_info

        return {"kind": "model", **mesh_info(path)}
    if suffix in IMAGE_SUFFIXES:
        return {"kind": "image", **image_info(path)}
    if suffix in (".jts", ".jtak", ".tra"):
        return _describe_poses(path)
    from .calibration import calibration_info

    return {"kind": "calibration", **calibration_info(path)}


def _describe_poses(path: Path) -> dict:
    from .pose_files import read_jts_rows, read_tra

    if path.suffix.lower() == ".tra":
        frames = read_tra(path)
        bones = max((len(f) for f in frames), default=0)
        tracked = sum(p is not None for f in frames for p in f)
        return {"kind": "poses", "format": "Autoscoper .tra", "frames": len(frames), "bones": bones, "tracked": tracked}
    rows = read_jts_rows(path)
    return {"kind": "poses", "format": "JointTrack " + path.suffix.lower(), "frames": int(len(rows))}


def _describe_folder(path: Path) -> dict:
    from .store import DB_NAME, Study

    if (path / DB_NAME).is_file():
        with Study.open(path, verify="quick") as study:
            return {"kind": "fluorokin study", **study.summary()}
    truth = path / "truth.json"
    if truth.is_file():
        import json

        data = json.loads(truth.read_text())
        return {
            "kind": "synthetic study",
            "subject": data.get("subject"),
            "motion": data.get("motion"),
            "views": data.get("views"),
            "frames": len(data.get("frames", [])),
        }
    raise ValueError(f"{path}: a folder, but not a study fluorokin knows (no study database, no truth.json)")
