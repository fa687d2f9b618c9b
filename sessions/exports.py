"""Exports of a study's poses and knee kinematics: CSV, Autoscoper ``.tra``, JointTrack ``.jts``, JSON; meshes.

Selection (every format): by default the **accepted** frames of each bone, with the pose
that was accepted; ``accepted_only=False`` exports every frame that has a pose (the
current one: optimised, else seed, or the given ``kind``). ``frames`` restricts to study
frame indices.

Poses are model -> world (camera 1), mm and degrees; the world is camera 1's frame (for a
JT_INTCALIB camera JointTrack's frame, for MayaCam its OpenCV frame), so a ``.jts`` or
``.tra`` written here re-imports through camera 1 unchanged.

* CSV: one row per exported frame and bone: ``frame`` (study index), ``frame_number``,
  ``bone``, ``pose_kind``, ``accepted_by``, ``accepted_at``, ``cost``, ``m00 .. m33`` (the 4x4,
  row-major, full precision), ``x_mm, y_mm, z_mm, z_rot_deg, x_rot_deg, y_rot_deg``
  (JT_EULER_312), then the knee's Grood & Suntay values for that frame (the same on
  the femur's and the tibia's row; empty when either is missing): ``flexion_deg,
  adduction_deg, internal_rotation_deg, ml_mm, ap_mm, pd_mm`` and ``kinematics``, which
  says how they were computed and whether they were smoothed
  (e.g. ``grood-suntay right; smoothed: gaussian sigma=2 frames``).
* ``.tra``: one line per study frame (all frames, so line i is frame i), 16 values per bone
  in the study's bone order (or ``bones``), NaN where a bone is not exported.
* ``.jts``: one bone; one row per exported frame, which must be every frame of the
  selection without gaps (a .jts cannot hold a gap: use .tra, or choose frames).
* JSON: everything above, with the conventions spelled out.
* Meshes: :func:`export_mesh` writes PLY or VTK with a per-vertex ``distance_mm`` scalar
  (signed distance to a reference surface, positive outside).

Round trips: :func:`read_export` reads the CSV and JSON back; ``.tra`` and ``.jts`` are
read by :mod:`sessions.pose_files`. Tests check ``import(export(x)) == x``.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from recon import kinematics
from recon.pose import Pose

from .atomic import atomic_write_text
from .store import Study, StudyError, _ranges

__all__ = ["ExportError", "select_poses", "knee_kinematics", "export_csv", "export_tra", "export_jts", "export_json",
           "export", "read_export", "export_mesh", "EXPORT_FORMATS", "CSV_COLUMNS"]

EXPORT_FORMATS = ("csv", "tra", "jts", "json")
_M_COLS = [f"m{i}{j}" for i in range(4) for j in range(4)]
_JT_COLS = ["x_mm", "y_mm", "z_mm", "z_rot_deg", "x_rot_deg", "y_rot_deg"]
CSV_COLUMNS = (["frame", "frame_number", "bone", "pose_kind", "accepted_by", "accepted_at", "cost"] + _M_COLS + _JT_COLS
               + list(kinematics.JOINT_FIELDS) + ["kinematics"])
KNEE_BONES = ("femur", "tibia")


class ExportError(StudyError):
    """An export that cannot be written as asked; nothing was written."""


def select_poses(study: Study, *, bones=None, accepted_only: bool = True, kind: str | None = None,
                 frames=None) -> dict:
    """The poses to export: ``{bone: {"frames": (K,) int, "matrices": (K, 4, 4), "kind": [..], "who": [..],
    "at": [..], "cost": [..]}}`` in frame order."""
    all_bones = study.bones()
    bones = list(all_bones if bones is None else bones)
    for b in bones:
        if b not in all_bones:
            raise ExportError(f"{study.folder}: no bone {b!r} (bones: {', '.join(all_bones) or 'none'})")
    wanted = None if frames is None else {int(f) for f in frames}
    conn = study.conn
    out = {}
    for bone in bones:
        if accepted_only:
            sql = ("SELECT a.idx, p.kind, p.matrix, a.who, a.at, p.cost FROM accepted a JOIN poses p "
                   "ON p.idx = a.idx AND p.bone = a.bone AND p.kind = a.pose_kind WHERE a.bone = ? ORDER BY a.idx")
            rows = conn.execute(sql, (bone,)).fetchall()
        else:
            kinds = ("optimised", "seed") if kind is None else (kind,)
            best: dict[int, tuple] = {}
            for k in reversed(kinds):  # later kinds in `kinds` have lower priority: write them first
                for idx, kk, blob, cost in conn.execute(
                        "SELECT idx, kind, matrix, cost FROM poses WHERE bone = ? AND kind = ?", (bone, k)):
                    best[idx] = (idx, kk, blob, None, None, cost)
            acc = {i: (w, a) for i, w, a in conn.execute("SELECT idx, who, at FROM accepted WHERE bone = ?", (bone,))}
            rows = []
            for idx in sorted(best):
                r = best[idx]
                w, a = acc.get(idx, (None, None))
                rows.append((r[0], r[1], r[2], w, a, r[5]))
        if wanted is not None:
            rows = [r for r in rows if r[0] in wanted]
        mats = np.array([np.frombuffer(r[2], dtype="<f8").reshape(4, 4) for r in rows]).reshape(-1, 4, 4)
        out[bone] = {"frames": np.array([r[0] for r in rows], dtype=np.int64), "matrices": mats,
                     "kind": [r[1] for r in rows], "who": [r[3] for r in rows], "at": [r[4] for r in rows],
                     "cost": [r[5] for r in rows]}
    return out


def knee_kinematics(study: Study, selection: dict, smoothing_sigma_frames: float | None = None) -> dict:
    """Grood & Suntay values for the frames where femur and tibia are both selected and have an ACS.

    Returns ``{"frames": (K,), "values": (K, 6) in JOINT_FIELDS order, "description": str}``
    (empty arrays and a reason when it cannot be computed).
    """
    empty = {"frames": np.zeros(0, np.int64), "values": np.zeros((0, 6))}
    bones = study.bones()
    if not all(b in bones for b in KNEE_BONES):
        return {**empty, "description": "no knee kinematics: the study needs bones named femur and tibia"}
    acs = {b: study.acs(b) for b in KNEE_BONES}
    if any(a is None for a in acs.values()):
        return {**empty, "description": "no knee kinematics: femur or tibia has no anatomical frame"}
    sel = {b: selection.get(b) for b in KNEE_BONES}
    if any(s is None for s in sel.values()):
        return {**empty, "description": "no knee kinematics: femur and tibia must both be exported"}
    f_idx = {int(f): i for i, f in enumerate(sel["femur"]["frames"])}
    common = [int(f) for f in sel["tibia"]["frames"] if int(f) in f_idx]
    t_idx = {int(f): i for i, f in enumerate(sel["tibia"]["frames"])}
    fm = np.array([sel["femur"]["matrices"][f_idx[f]] for f in common]).reshape(-1, 4, 4)
    tm = np.array([sel["tibia"]["matrices"][t_idx[f]] for f in common]).reshape(-1, 4, 4)
    side = study.side
    method = (f"grood-suntay {side}; femur ACS {study.model('femur')['acs_method']}, "
              f"tibia ACS {study.model('tibia')['acs_method']}")
    if not common:
        return {**empty, "description": method}
    jk = kinematics.grood_suntay(fm @ acs["femur"], tm @ acs["tibia"], side=side)
    values = jk.as_array()
    if smoothing_sigma_frames:
        numbers = study.frame_numbers()[np.array(common)]
        values = np.c_[kinematics.smooth_series(numbers, values[:, :3], smoothing_sigma_frames, angles=True),
                       kinematics.smooth_series(numbers, values[:, 3:], smoothing_sigma_frames)]
        method += f"; smoothed: gaussian sigma={smoothing_sigma_frames:g} frames"
    else:
        method += "; not smoothed"
    return {"frames": np.array(common, dtype=np.int64), "values": values, "description": method}


def _num(v) -> str:
    if v is None:
        return ""
    v = float(v)
    return "nan" if math.isnan(v) else repr(v)


def _jt(matrices: np.ndarray) -> np.ndarray:
    if len(matrices) == 0:
        return np.zeros((0, 6))
    zxy = Rotation.from_matrix(matrices[:, :3, :3]).as_euler("ZXY", degrees=True)
    return np.c_[matrices[:, :3, 3], zxy]


def _rows(study: Study, selection: dict, knee: dict):
    numbers = study.frame_numbers()
    kin = {int(f): v for f, v in zip(knee["frames"], knee["values"])}
    entries = []
    for bone, sel in selection.items():
        jt = _jt(sel["matrices"])
        for i, f in enumerate(sel["frames"]):
            entries.append((int(f), bone, i, jt[i], sel))
    order = {b: k for k, b in enumerate(selection)}
    entries.sort(key=lambda e: (e[0], order[e[1]]))
    for f, bone, i, jt, sel in entries:
        k = kin.get(f)
        yield f, int(numbers[f]), bone, sel["kind"][i], sel["who"][i], sel["at"][i], sel["cost"][i], \
            sel["matrices"][i], jt, k


def export_csv(study: Study, path, *, smoothing_sigma_frames: float | None = None, **selection_kw) -> dict:
    selection = select_poses(study, **selection_kw)
    knee = knee_kinematics(study, selection, smoothing_sigma_frames)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_COLUMNS)
    n = 0
    for f, number, bone, kind, who, at, cost, m, jt, k in _rows(study, selection, knee):
        joint = ["" for _ in kinematics.JOINT_FIELDS] if k is None else [_num(v) for v in k]
        w.writerow([f, number, bone, kind, who or "", at or "", _num(cost)] + [repr(float(v)) for v in m.ravel()]
                   + [repr(float(v)) for v in jt] + joint + ["" if k is None else knee["description"]])
        n += 1
    atomic_write_text(path, buf.getvalue())
    return {"rows": n, "kinematics_frames": int(len(knee["frames"])), "kinematics": knee["description"]}


def export_tra(study: Study, path, *, bones=None, **selection_kw) -> dict:
    from .pose_files import write_tra

    selection = select_poses(study, bones=bones, **selection_kw)
    n = study.n_frames
    table = [[None] * len(selection) for _ in range(n)]
    for j, (bone, sel) in enumerate(selection.items()):
        for f, m in zip(sel["frames"], sel["matrices"]):
            table[int(f)][j] = Pose(m)
    write_tra(path, table)
    return {"rows": n, "bones": list(selection), "poses": int(sum(len(s["frames"]) for s in selection.values()))}


def export_jts(study: Study, path, *, bone: str | None = None, frames=None, **selection_kw) -> dict:
    from .pose_files import write_jts

    bones = study.bones()
    if bone is None:
        if len(bones) != 1:
            raise ExportError(f"a .jts file holds one bone; say which (--bone {'|'.join(bones)})")
        bone = bones[0]
    selection = select_poses(study, bones=[bone], frames=frames, **selection_kw)[bone]
    expected = sorted(int(f) for f in frames) if frames is not None else list(range(study.n_frames))
    have = set(int(f) for f in selection["frames"])
    missing = [f for f in expected if f not in have]
    if missing:
        what = "accepted" if selection_kw.get("accepted_only", True) else "posed"
        raise ExportError(f"{bone}: frame(s) {_ranges(missing)} are not {what}; a .jts has one row per frame and "
                          "cannot hold gaps (accept them, choose --frames, or export .tra)")
    order = {int(f): i for i, f in enumerate(selection["frames"])}
    write_jts(path, [Pose(selection["matrices"][order[f]]) for f in expected])
    return {"rows": len(expected), "bone": bone}


def export_json(study: Study, path, *, smoothing_sigma_frames: float | None = None, **selection_kw) -> dict:
    selection = select_poses(study, **selection_kw)
    knee = knee_kinematics(study, selection, smoothing_sigma_frames)
    frames: dict[int, dict] = {}
    for f, number, bone, kind, who, at, cost, m, jt, k in _rows(study, selection, knee):
        entry = frames.setdefault(f, {"frame": f, "frame_number": number, "bones": {}, "knee": None})
        entry["bones"][bone] = {"matrix": m.tolist(), "jt_euler_312": jt.tolist(), "pose_kind": kind,
                                "accepted_by": who, "accepted_at": at, "cost": cost}
        if k is not None:
            entry["knee"] = {name: (None if math.isnan(v) else float(v)) for name, v in zip(kinematics.JOINT_FIELDS, k)}
    doc = {
        "format": "fluorokin-export", "version": 1, "study": study.name, "side": study.side,
        "selection": {"accepted_only": selection_kw.get("accepted_only", True), "kind": selection_kw.get("kind"),
                      "bones": list(selection)},
        "conventions": {
            "matrix": "4x4 model -> world (camera 1), mm, row-major nested lists",
            "jt_euler_312": "x, y, z (mm), z_rot, x_rot, y_rot (deg); R = Rz Rx Ry",
            "knee": "Grood & Suntay: flexion (+ ankle posterior), adduction (+ varus), internal rotation (+), "
                    "ml (+ tibia lateral), ap (+ tibia anterior), pd (+ tibia proximal) along e1, e2, e3 "
                    "(see recon.kinematics)",
        },
        "kinematics": {"description": knee["description"],
                       "smoothed": bool(smoothing_sigma_frames),
                       "smoothing_sigma_frames": smoothing_sigma_frames or None},
        "frames": [frames[f] for f in sorted(frames)],
    }
    atomic_write_text(path, json.dumps(doc, indent=1, allow_nan=False) + "\n")
    return {"frames": len(frames), "kinematics": knee["description"]}


def export(study: Study, fmt: str, path, **kw) -> dict:
    """Dispatch on ``fmt`` (csv, tra, jts, json)."""
    fmt = fmt.lower()
    if fmt == "csv":
        kw.pop("bone", None)
        return export_csv(study, path, **kw)
    if fmt == "tra":
        kw.pop("smoothing_sigma_frames", None)
        bone = kw.pop("bone", None)
        return export_tra(study, path, bones=[bone] if bone else kw.pop("bones", None), **kw)
    if fmt == "jts":
        kw.pop("smoothing_sigma_frames", None)
        return export_jts(study, path, **kw)
    if fmt == "json":
        kw.pop("bone", None)
        return export_json(study, path, **kw)
    raise ExportError(f"unknown export format {fmt!r} (one of {', '.join(EXPORT_FORMATS)})")


def read_export(path) -> dict[str, dict[int, np.ndarray]]:
    """A fluorokin CSV or JSON export back as ``{bone: {frame: 4x4 matrix}}``."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ExportError(f"{path}: file not found") from None
    out: dict[str, dict[int, np.ndarray]] = {}
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except ValueError as exc:
            raise ExportError(f"{path}: not valid JSON ({exc})") from None
        if doc.get("format") != "fluorokin-export":
            raise ExportError(f"{path}: not a fluorokin export (format {doc.get('format')!r})")
        for fr in doc["frames"]:
            for bone, b in fr["bones"].items():
                out.setdefault(bone, {})[int(fr["frame"])] = np.asarray(b["matrix"], float)
        return out
    reader = csv.DictReader(io.StringIO(text))
    missing = [c for c in ("frame", "bone", *_M_COLS) if c not in (reader.fieldnames or [])]
    if missing:
        raise ExportError(f"{path}: not a fluorokin CSV export (missing columns {', '.join(missing[:4])})")
    for line, row in enumerate(reader, start=2):
        try:
            m = np.array([float(row[c]) for c in _M_COLS]).reshape(4, 4)
            out.setdefault(row["bone"], {})[int(row["frame"])] = m
        except (TypeError, ValueError):
            raise ExportError(f"{path}: line {line} has a value that is not a number") from None
    return out


def export_mesh(study: Study, path, *, bone: str | None = None, mesh_id: int | None = None, reference=None) -> dict:
    """Write a study mesh (a reconstructed mesh ``mesh_id``, else the bone's model) as PLY or VTK.

    ``reference``: a mesh file, a bone name (its model) or ``"truth"`` (``evaluation/<bone>_true.ply``);
    when given, a per-vertex ``distance_mm`` scalar (signed, + outside the reference) is written.
    """
    from recon.surface_distance import point_to_surface

    from .models import load_mesh, save_mesh

    path = Path(path)
    if path.suffix.lower() not in (".ply", ".vtk"):
        raise ExportError(f"{path}: meshes are exported as .ply or .vtk")
    if mesh_id is not None:
        rows = [m for m in study.meshes() if m["id"] == int(mesh_id)]
        if not rows:
            raise ExportError(f"{study.folder}: no mesh #{mesh_id}")
        bone = rows[0]["bone"]
        mesh = load_mesh(study.folder / rows[0]["path"], kind="other", name=bone)
    else:
        if bone is None:
            raise ExportError("say which mesh to export (--bone or a mesh id)")
        mesh = study.load_model_mesh(bone)
    scalars = None
    stats = {}
    if reference is not None:
        if reference == "truth":
            ref_path = study.folder / "evaluation" / f"{bone}_true.ply"
        elif reference in study.bones():
            ref_path = study.model_path(reference)
        else:
            ref_path = Path(reference)
        if not ref_path.is_file():
            raise ExportError(f"{ref_path}: reference mesh not found")
        ref = load_mesh(ref_path, kind="other")
        d = point_to_surface(mesh.vertices, ref.vertices, ref.faces)
        scalars = {"distance_mm": d}
        stats = {"distance_mean_mm": float(np.mean(np.abs(d))), "distance_rms_mm": float(np.sqrt(np.mean(d ** 2))),
                 "distance_max_mm": float(np.max(np.abs(d)))}
    save_mesh(path, mesh, vertex_scalars=scalars)
    return {"vertices": mesh.n_vertices, **stats}
