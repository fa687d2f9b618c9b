"""The study store: one SQLite database per study folder, crash-safe, with an append-only history.

A study folder::

    STUDY/
      study.sqlite            the database (WAL journal: study.sqlite-wal / -shm while open)
      frames/<camera>/NNNNNN.<ext>   imported frames (content sha256 recorded, checked on open)
      calibration/<camera>.txt       the imported calibration files (sha256 recorded)
      models/<bone>.<ext>            the bone/implant models (SSM bones written as PLY)
      meshes/                        reconstructed meshes (sha256 recorded)
      evaluation/                    ground truth kept for evaluation (synthetic studies)

What the database holds (schema version :data:`SCHEMA_VERSION`, ``PRAGMA user_version``):

* ``cameras`` (calibration, native pose frame, order; camera 1 defines the world frame),
  ``frames`` (study frame index -> sequence frame number) and ``frame_files``
  (per camera and frame: path, sha256, size);
* ``models`` per bone: ``mesh`` file or ``ssm`` bone, landmarks, anatomical frame (ACS);
* per frame and bone: ``poses`` of kind ``seed`` (manual), ``optimised`` (with cost,
  uncertainty and optimiser settings as JSON, and a review flag) or ``reference``
  (external reference or synthetic truth, for evaluation); ``accepted`` (by whom,
  when, which pose); ``contours`` (per camera and bone: polylines in pixels); ``notes``;
* ``shape_results`` and reconstructed ``meshes``;
* ``events``: the append-only history (triggers refuse UPDATE and DELETE). Every change
  is one event holding the before/after rows it touched, who and when.

Guarantees
----------
* Every write is one ``BEGIN IMMEDIATE`` transaction (writers are serialised; a writer
  waits up to ``busy_timeout`` for another) with ``synchronous=FULL`` in WAL mode: a
  committed change survives a killed process and a power cut; an uncommitted one leaves
  no trace.
* Every row's ``revision`` is the id of the event that last wrote it (monotonic, never
  reused). Writers that read a row earlier can pass ``expected_revision``: if someone
  else changed the row since, the write is refused with :class:`StudyConflictError`
  (two browser tabs never silently overwrite each other); without it, writes are simply
  serialised and both are in the history.
* Undo / redo are linear (a new change after an undo drops the redo stack) and are
  themselves appended as events; undo refuses (conflict) if the rows no longer hold
  what the event wrote.
* Changing the pose of an accepted frame and bone revokes its acceptance in the same
  event (an acceptance attests one pose).

Units: mm, degrees at user-facing surfaces; matrices are model -> world (camera 1), 4x4.
"""

from __future__ import annotations

import getpass
import hashlib
import json
import os
import sqlite3
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from recon.camera import Camera, Distortion
from recon.pose import Pose

__all__ = [
    "StudyError", "StudyConflictError", "StudyIntegrityError", "StudyNotFoundError", "Study", "PoseRecord",
    "Event", "SCHEMA_VERSION", "DB_NAME", "POSE_KINDS", "current_user", "sha256_file", "camera_to_json",
    "camera_from_json", "parse_frame_ranges",
]

DB_NAME = "study.sqlite"
SCHEMA_VERSION = 2
POSE_KINDS = ("seed", "optimised", "reference")
BUSY_TIMEOUT_MS = 10_000


class StudyError(ValueError):
    """A study that cannot be used as asked; the message names the study and the problem."""


class StudyNotFoundError(StudyError):
    pass


class StudyConflictError(StudyError):
    """Someone else changed what this writer was about to change; reload and retry."""


class StudyIntegrityError(StudyError):
    """A file of the study is missing or its content no longer matches its recorded hash."""


def current_user(user: str | None = None) -> str:
    """``user``, else ``$FLUOROKIN_USER``, else the login name."""
    if user:
        return str(user)
    env = os.environ.get("FLUOROKIN_USER")
    if env:
        return env
    try:
        return getpass.getuser()
    except Exception:  # no login name in some containers
        return "unknown"


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------
# Schema
# ---------------------------------------------------------------------------------------------
_SCHEMA_V1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE cameras (
    name TEXT PRIMARY KEY,
    position INTEGER NOT NULL UNIQUE,
    native TEXT NOT NULL CHECK (native IN ('jointtrack', 'opencv')),
    calibration_file TEXT NOT NULL,
    calibration_sha256 TEXT NOT NULL,
    calibration_format TEXT NOT NULL,
    camera_json TEXT NOT NULL,
    source TEXT NOT NULL
);
CREATE TABLE frames (
    idx INTEGER PRIMARY KEY CHECK (idx >= 0),
    number INTEGER NOT NULL UNIQUE
);
CREATE TABLE frame_files (
    camera TEXT NOT NULL REFERENCES cameras(name),
    idx INTEGER NOT NULL REFERENCES frames(idx),
    path TEXT NOT NULL UNIQUE,
    sha256 TEXT NOT NULL,
    size INTEGER NOT NULL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    dtype TEXT NOT NULL,
    source TEXT NOT NULL,
    PRIMARY KEY (camera, idx)
) WITHOUT ROWID;
CREATE TABLE models (
    bone TEXT PRIMARY KEY,
    position INTEGER NOT NULL UNIQUE,
    kind TEXT NOT NULL CHECK (kind IN ('mesh', 'ssm')),
    spec TEXT NOT NULL,
    path TEXT NOT NULL,
    sha256 TEXT NOT NULL,
    n_vertices INTEGER NOT NULL,
    n_faces INTEGER NOT NULL,
    landmarks_json TEXT,
    acs_json TEXT,
    acs_method TEXT
);
CREATE TABLE poses (
    idx INTEGER NOT NULL REFERENCES frames(idx),
    bone TEXT NOT NULL REFERENCES models(bone),
    kind TEXT NOT NULL CHECK (kind IN ('seed', 'optimised', 'reference')),
    matrix BLOB NOT NULL CHECK (length(matrix) = 128),
    cost REAL,
    uncertainty_json TEXT,
    settings_json TEXT,
    source TEXT,
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL,
    PRIMARY KEY (idx, bone, kind)
) WITHOUT ROWID;
CREATE TABLE accepted (
    idx INTEGER NOT NULL REFERENCES frames(idx),
    bone TEXT NOT NULL REFERENCES models(bone),
    pose_kind TEXT NOT NULL,
    pose_revision INTEGER NOT NULL,
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL,
    PRIMARY KEY (idx, bone)
) WITHOUT ROWID;
CREATE TABLE contours (
    idx INTEGER NOT NULL REFERENCES frames(idx),
    camera TEXT NOT NULL REFERENCES cameras(name),
    bone TEXT NOT NULL REFERENCES models(bone),
    polylines_json TEXT NOT NULL,
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL,
    PRIMARY KEY (idx, camera, bone)
) WITHOUT ROWID;
CREATE TABLE notes (
    idx INTEGER NOT NULL REFERENCES frames(idx),
    bone TEXT NOT NULL DEFAULT '',
    text TEXT NOT NULL,
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL,
    PRIMARY KEY (idx, bone)
) WITHOUT ROWID;
CREATE TABLE shape_results (
    id INTEGER PRIMARY KEY,
    bone TEXT NOT NULL,
    method TEXT NOT NULL,
    parameters_json TEXT NOT NULL,
    cost REAL,
    settings_json TEXT,
    frames_json TEXT,
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL
);
CREATE TABLE meshes (
    id INTEGER PRIMARY KEY,
    bone TEXT NOT NULL,
    role TEXT NOT NULL,
    path TEXT NOT NULL UNIQUE,
    sha256 TEXT NOT NULL,
    n_vertices INTEGER NOT NULL,
    shape_result_id INTEGER REFERENCES shape_results(id),
    revision INTEGER NOT NULL,
    who TEXT NOT NULL,
    at TEXT NOT NULL
);
CREATE TABLE events (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    at TEXT NOT NULL,
    who TEXT NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('do', 'undo', 'redo', 'log')),
    action TEXT NOT NULL,
    summary TEXT NOT NULL,
    ref INTEGER REFERENCES events(id),
    undoable INTEGER NOT NULL,
    changes_json TEXT NOT NULL
);
CREATE INDEX events_ref ON events(ref);
CREATE INDEX events_kind ON events(kind, id);
CREATE TRIGGER events_no_update BEFORE UPDATE ON events
    BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
CREATE TRIGGER events_no_delete BEFORE DELETE ON events
    BEGIN SELECT RAISE(ABORT, 'the event log is append-only'); END;
"""

# Version 2: review flags on poses (the registration issue flags outlier frames).
_MIGRATIONS = {
    2: """
ALTER TABLE poses ADD COLUMN flagged INTEGER NOT NULL DEFAULT 0;
ALTER TABLE poses ADD COLUMN flag_reason TEXT;
""",
}

#: The tables whose rows events change: (key columns, value columns). ``revision``, ``who``
#: and ``at`` are bookkeeping: compared rows ignore them.
_TABLES = {
    "poses": (("idx", "bone", "kind"), ("matrix", "cost", "uncertainty_json", "settings_json", "source", "flagged",
                                         "flag_reason", "revision", "who", "at")),
    "accepted": (("idx", "bone"), ("pose_kind", "pose_revision", "revision", "who", "at")),
    "contours": (("idx", "camera", "bone"), ("polylines_json", "revision", "who", "at")),
    "notes": (("idx", "bone"), ("text", "revision", "who", "at")),
    "shape_results": (("id",), ("bone", "method", "parameters_json", "cost", "settings_json", "frames_json",
                                "revision", "who", "at")),
    "meshes": (("id",), ("bone", "role", "path", "sha256", "n_vertices", "shape_result_id", "revision", "who", "at")),
    "models": (("bone",), ("position", "kind", "spec", "path", "sha256", "n_vertices", "n_faces", "landmarks_json",
                           "acs_json", "acs_method")),
    # calibration / distortion changes after the import (Study.set_camera) are events too
    "cameras": (("name",), ("position", "native", "calibration_file", "calibration_sha256", "calibration_format",
                            "camera_json", "source")),
}
_BOOKKEEPING = ("revision", "who", "at")


def _encode_value(column: str, value):
    if column == "matrix" and value is not None:
        return np.frombuffer(value, dtype="<f8").tolist()
    return value


def _decode_value(column: str, value):
    if column == "matrix" and value is not None:
        return np.asarray(value, dtype="<f8").tobytes()
    return value


def _matrix_blob(pose) -> bytes:
    m = pose.matrix if isinstance(pose, Pose) else Pose(np.asarray(pose, float)).matrix
    return np.ascontiguousarray(m, dtype="<f8").tobytes()


def _blob_matrix(blob: bytes) -> np.ndarray:
    return np.frombuffer(blob, dtype="<f8").reshape(4, 4).copy()


# ---------------------------------------------------------------------------------------------
# Camera (de)serialisation
# ---------------------------------------------------------------------------------------------
def camera_to_json(camera: Camera, distortion_model: dict | None = None) -> str:
    """The camera record's JSON. ``distortion`` holds the Brown-Conrady coefficients the camera
    applies; ``distortion_model`` (optional) the full measured model as
    :func:`sessions.calibration.distortion_to_dict` writes it (grid warp, statistics)."""
    d = camera.distortion
    out = {
        "name": camera.name, "width": camera.width, "height": camera.height, "fx": camera.fx, "fy": camera.fy,
        "cx": camera.cx, "cy": camera.cy, "skew": camera.skew, "pixel_pitch_mm": camera.pixel_pitch_mm,
        "world_to_camera": np.asarray(camera.world_to_camera).tolist(),
        "distortion": None if d is None else [float(d.k1), float(d.k2), float(d.p1), float(d.p2), float(d.k3)],
    }
    if distortion_model is not None:
        out["distortion_model"] = distortion_model
    return json.dumps(out)


def camera_from_json(text: str) -> Camera:
    d = json.loads(text)
    dist = d.get("distortion")
    return Camera(
        width=d["width"], height=d["height"], fx=d["fx"], fy=d["fy"], cx=d["cx"], cy=d["cy"],
        world_to_camera=np.asarray(d["world_to_camera"], float), pixel_pitch_mm=d.get("pixel_pitch_mm"),
        distortion=None if dist is None else Distortion(*dist), skew=d.get("skew", 0.0), name=d.get("name", "cam1"),
    )


# ---------------------------------------------------------------------------------------------
# Records
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PoseRecord:
    """One stored pose of a frame and bone."""

    frame: int
    bone: str
    kind: str
    pose: Pose
    cost: float | None
    uncertainty: dict | None
    settings: dict | None
    source: str | None
    flagged: bool
    flag_reason: str | None
    revision: int
    who: str
    at: str


@dataclass(frozen=True)
class Event:
    """One entry of the history (audit view)."""

    id: int
    at: str
    who: str
    kind: str          # do | undo | redo | log
    action: str
    summary: str
    ref: int | None    # the event an undo/redo acted on
    undoable: bool
    changes: list = field(default_factory=list, repr=False)
    state: str = ""    # for 'do' events: applied | undone


@dataclass
class _Change:
    table: str
    key: tuple
    before: dict | None
    after: dict | None

    def as_json(self) -> dict:
        enc = lambda row: None if row is None else {c: _encode_value(c, v) for c, v in row.items()}  # noqa: E731
        return {"t": self.table, "k": list(self.key), "b": enc(self.before), "a": enc(self.after)}

    @classmethod
    def from_json(cls, d: dict) -> "_Change":
        dec = lambda row: None if row is None else {c: _decode_value(c, v) for c, v in row.items()}  # noqa: E731
        return cls(d["t"], tuple(d["k"]), dec(d["b"]), dec(d["a"]))


def _content(row: dict | None) -> dict | None:
    return None if row is None else {k: v for k, v in row.items() if k not in _BOOKKEEPING}


# ---------------------------------------------------------------------------------------------
# The study
# ---------------------------------------------------------------------------------------------
class _Tx:
    """An open write transaction: collects the changes of one event."""

    def __init__(self, study: "Study", action: str, who: str):
        self.study, self.action, self.who = study, action, who
        self.changes: list[_Change] = []
        self.summary_parts: list[str] = []
        self.event_id = study._next_event_id()
        self.at = _now()

    def read(self, table: str, key: tuple) -> dict | None:
        return self.study._read_row(table, key)

    def write(self, table: str, key: tuple, after: dict | None, *, stamp: bool = True) -> dict | None:
        """Set a row (``None`` deletes it); records the change. Returns the row before."""
        before = self.read(table, key)
        if after is not None and stamp and "revision" in _TABLES[table][1]:
            after = {**after, "revision": self.event_id, "who": self.who, "at": self.at}
        if after is None and before is None:
            return None
        self.study._apply_row(table, key, after)
        self.changes.append(_Change(table, tuple(key), before, after))
        return before

    def note(self, text: str) -> None:
        self.summary_parts.append(text)


class Study:
    """A study folder and its database. Use :meth:`create` or :meth:`open` (or ``with Study.open(...)``)."""

    def __init__(self, folder: Path, conn: sqlite3.Connection, user: str | None = None):
        self.folder = Path(folder)
        self._conn = conn
        self.user = current_user(user)
        self.problems: list[str] = []
        self._camera_cache: dict[str, Camera] | None = None
        # One connection may be shared by threads (the viewer's callbacks run in a pool): writes
        # from different threads are serialised here, as writes from other processes are by SQLite.
        self._mutex = threading.RLock()

    # -- lifecycle --------------------------------------------------------------------------
    @staticmethod
    def _connect(db: Path) -> sqlite3.Connection:
        conn = sqlite3.connect(str(db), timeout=BUSY_TIMEOUT_MS / 1000.0, isolation_level=None,
                               check_same_thread=False)
        conn.execute(f"PRAGMA busy_timeout = {BUSY_TIMEOUT_MS}")
        mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
        if str(mode).lower() != "wal":
            conn.close()
            raise StudyError(f"{db}: could not switch the database to WAL journaling (got {mode!r})")
        conn.execute("PRAGMA synchronous = FULL")
        conn.execute("PRAGMA foreign_keys = ON")
        return conn

    @classmethod
    def create(cls, folder, *, name: str | None = None, side: str = "right", user: str | None = None) -> "Study":
        """A new, empty study in ``folder`` (created; it must not hold a study already)."""
        folder = Path(folder)
        if side not in ("right", "left"):
            raise StudyError(f"side must be 'right' or 'left', got {side!r}")
        if (folder / DB_NAME).exists():
            raise StudyError(f"{folder}: a study already exists there")
        folder.mkdir(parents=True, exist_ok=True)
        conn = cls._connect(folder / DB_NAME)
        study = cls(folder, conn, user)
        with study._lock():
            for statement in _split_sql(_SCHEMA_V1):
                conn.execute(statement)
            for version in sorted(_MIGRATIONS):
                for statement in _split_sql(_MIGRATIONS[version]):
                    conn.execute(statement)
            conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION}")
            meta = {"name": name or folder.name, "side": side, "created_at": _now(), "created_by": study.user,
                    "fluorokin_schema": str(SCHEMA_VERSION)}
            conn.executemany("INSERT INTO meta (key, value) VALUES (?, ?)", meta.items())
            study._log("create", f"created study {meta['name']!r} ({side} knee)")
        return study

    @classmethod
    def open(cls, folder, *, user: str | None = None, verify: str = "full", strict: bool = True) -> "Study":
        """Open a study; migrate an older schema; check the recorded files.

        ``verify``: ``"full"`` rehashes every frame, calibration and model file (sha256),
        ``"quick"`` checks that they exist with the recorded size, ``"none"`` skips the check.
        Problems raise :class:`StudyIntegrityError` (``strict``) or are listed in
        :attr:`problems`.
        """
        folder = Path(folder)
        db = folder / DB_NAME
        if not db.is_file():
            raise StudyNotFoundError(f"{folder}: not a fluorokin study (no {DB_NAME})")
        conn = cls._connect(db)
        study = cls(folder, conn, user)
        try:
            study._migrate()
            study._clean_staging()
            if verify != "none":
                study.problems = study.check_files(full=(verify == "full"))
                if study.problems and strict:
                    shown = "; ".join(study.problems[:5])
                    more = f" (and {len(study.problems) - 5} more)" if len(study.problems) > 5 else ""
                    raise StudyIntegrityError(f"{folder}: {len(study.problems)} file problem(s): {shown}{more}")
        except BaseException:
            conn.close()
            raise
        return study

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> "Study":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def conn(self) -> sqlite3.Connection:
        if self._conn is None:
            raise StudyError(f"{self.folder}: the study is closed")
        return self._conn

    def _migrate(self) -> None:
        version = self.conn.execute("PRAGMA user_version").fetchone()[0]
        if version == SCHEMA_VERSION:
            return
        if version > SCHEMA_VERSION:
            raise StudyError(f"{self.folder}: the study's schema version {version} is newer than this fluorokin "
                             f"supports ({SCHEMA_VERSION}); upgrade fluorokin to open it")
        if version < 1:
            raise StudyError(f"{self.folder}: {DB_NAME} is not a fluorokin study database (schema version {version})")
        with self._lock():
            for target in range(version + 1, SCHEMA_VERSION + 1):
                for statement in _split_sql(_MIGRATIONS[target]):
                    self.conn.execute(statement)
                self.conn.execute(f"PRAGMA user_version = {target}")
                self.conn.execute("UPDATE meta SET value = ? WHERE key = 'fluorokin_schema'", (str(target),))
            self._log("migrate", f"migrated the schema from version {version} to {SCHEMA_VERSION}")

    def _clean_staging(self) -> None:
        """Remove staging folders left by an import that was killed before it finished."""
        import shutil

        for p in self.folder.glob(".staging-*"):
            shutil.rmtree(p, ignore_errors=True)

    # -- transactions -----------------------------------------------------------------------
    @contextmanager
    def _lock(self):
        """BEGIN IMMEDIATE ... COMMIT (ROLLBACK on error)."""
        with self._mutex:
            conn = self.conn
            if conn.in_transaction:
                yield conn
                return
            conn.execute("BEGIN IMMEDIATE")
            try:
                yield conn
            except BaseException:
                if conn.in_transaction:
                    conn.execute("ROLLBACK")
                raise
            conn.execute("COMMIT")

    @contextmanager
    def transaction(self, action: str, who: str | None = None, undoable: bool = True):
        """Group several changes into one event (one undo step): ``with study.transaction("...") as tx:``."""
        with self._mutex:
            if self.conn.in_transaction:
                raise StudyError("transactions do not nest")
            with self._lock():
                tx = _Tx(self, action, current_user(who) if who else self.user)
                tx.undoable = undoable
                yield tx
                if tx.changes or not undoable:
                    self._append_event(tx, "do", None, undoable)

    def _next_event_id(self) -> int:
        row = self.conn.execute("SELECT seq FROM sqlite_sequence WHERE name = 'events'").fetchone()
        return (row[0] if row else 0) + 1

    def _append_event(self, tx: _Tx, kind: str, ref: int | None, undoable: bool) -> int:
        summary = "; ".join(tx.summary_parts) or tx.action
        self.conn.execute(
            "INSERT INTO events (id, at, who, kind, action, summary, ref, undoable, changes_json) "
            "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (tx.event_id, tx.at, tx.who, kind, tx.action, summary, ref, int(undoable),
             json.dumps([c.as_json() for c in tx.changes], separators=(",", ":"))),
        )
        return tx.event_id

    def _log(self, action: str, summary: str, who: str | None = None) -> int:
        """A non-undoable audit event (imports, creation, migrations). Must be inside ``_lock``."""
        tx = _Tx(self, action, current_user(who) if who else self.user)
        tx.note(summary)
        return self._append_event(tx, "log", None, False)

    def _read_row(self, table: str, key: tuple) -> dict | None:
        keys, values = _TABLES[table]
        where = " AND ".join(f"{k} = ?" for k in keys)
        cur = self.conn.execute(f"SELECT {', '.join(values)} FROM {table} WHERE {where}", tuple(key))
        row = cur.fetchone()
        return None if row is None else dict(zip(values, row))

    def _apply_row(self, table: str, key: tuple, row: dict | None) -> None:
        if table == "cameras":
            self._camera_cache = None
        keys, values = _TABLES[table]
        where = " AND ".join(f"{k} = ?" for k in keys)
        if row is None:
            self.conn.execute(f"DELETE FROM {table} WHERE {where}", tuple(key))
            return
        cols = list(keys) + [c for c in values if c in row]
        params = tuple(key) + tuple(row[c] for c in values if c in row)
        updates = ", ".join(f"{c} = excluded.{c}" for c in values if c in row)
        self.conn.execute(
            f"INSERT INTO {table} ({', '.join(cols)}) VALUES ({', '.join('?' * len(cols))}) "
            f"ON CONFLICT ({', '.join(keys)}) DO UPDATE SET {updates}",
            params,
        )

    # -- study-level facts ----------------------------------------------------------------
    def meta(self, key: str, default=None):
        row = self.conn.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        return default if row is None else row[0]

    @property
    def name(self) -> str:
        return self.meta("name", self.folder.name)

    @property
    def side(self) -> str:
        return self.meta("side", "right")

    @property
    def schema_version(self) -> int:
        return int(self.conn.execute("PRAGMA user_version").fetchone()[0])

    @property
    def revision(self) -> int:
        """The id of the latest event: changes whenever anything in the study changes."""
        row = self.conn.execute("SELECT seq FROM sqlite_sequence WHERE name = 'events'").fetchone()
        return int(row[0]) if row else 0

    @property
    def n_frames(self) -> int:
        return int(self.conn.execute("SELECT count(*) FROM frames").fetchone()[0])

    def frame_numbers(self) -> np.ndarray:
        """Sequence frame number of each study frame index (from the file names or the import)."""
        rows = self.conn.execute("SELECT number FROM frames ORDER BY idx").fetchall()
        return np.array([r[0] for r in rows], dtype=np.int64)

    def camera_names(self) -> list[str]:
        return [r[0] for r in self.conn.execute("SELECT name FROM cameras ORDER BY position")]

    def cameras(self) -> dict[str, Camera]:
        """Camera name -> :class:`recon.Camera` (world = camera 1), in order."""
        if self._camera_cache is None:
            rows = self.conn.execute("SELECT name, camera_json FROM cameras ORDER BY position").fetchall()
            self._camera_cache = {name: camera_from_json(text) for name, text in rows}
        return dict(self._camera_cache)

    def camera(self, name: str) -> Camera:
        cams = self.cameras()
        if name not in cams:
            raise StudyError(f"{self.folder}: no camera {name!r} (cameras: {', '.join(cams) or 'none'})")
        return cams[name]

    def camera_native(self, name: str) -> str:
        """``"jointtrack"`` or ``"opencv"``: the frame poses given 'in this camera' are expressed in."""
        self.camera(name)
        return self.conn.execute("SELECT native FROM cameras WHERE name = ?", (name,)).fetchone()[0]

    def distortion_model(self, name: str):
        """The measured distortion of camera ``name`` (a
        :class:`recon.distortion.DistortionCalibration`, see :meth:`set_camera`), or None."""
        self.camera(name)
        text = self.conn.execute("SELECT camera_json FROM cameras WHERE name = ?", (name,)).fetchone()[0]
        d = json.loads(text).get("distortion_model")
        if d is None:
            return None
        from .calibration import distortion_from_dict

        return distortion_from_dict(d, where=f"{self.folder}: camera {name!r}")

    def set_camera(self, name: str, camera: Camera | None = None, *, distortion=None, clear_distortion: bool = False,
                   source: str | None = None, who: str | None = None) -> int:
        """Replace camera ``name``'s calibration and/or distortion (one undoable event).

        ``camera``: new intrinsics/extrinsics (world = camera 1, as every camera of the study);
        None keeps the stored ones. ``distortion``: a
        :class:`recon.distortion.DistortionCalibration` measured on this camera's frames: its
        Brown-Conrady model (refitted to this camera's K if it was fitted with another) becomes
        the camera's distortion -- so every consumer of :meth:`cameras` (overlay, registration,
        viewer) projects through it onto the raw frames -- and the whole model (grid warp,
        statistics) is kept with the camera record (:meth:`distortion_model`).
        ``clear_distortion`` removes both. Returns the event id.
        """
        with self.transaction(f"calibrate {name}", who) as tx:
            before = tx.read("cameras", (name,))
            if before is None:
                raise StudyError(f"{self.folder}: no camera {name!r} (cameras: {', '.join(self.camera_names()) or 'none'})")
            record = json.loads(before["camera_json"])
            current = camera_from_json(before["camera_json"])
            new = current if camera is None else camera
            if camera is not None:
                if (new.width, new.height) != (current.width, current.height):
                    raise StudyError(f"{self.folder}: camera {name!r} has {current.width}x{current.height} frames; "
                                     f"the new calibration is for {new.width}x{new.height}")
                from dataclasses import replace as _replace

                from recon.camera import JOINTTRACK_TO_OPENCV

                new = _replace(new, name=name)
                first = self.camera_names()[0] == name
                if first and not (np.allclose(new.world_to_camera, np.eye(4), atol=1e-9)
                                  or np.allclose(new.world_to_camera, JOINTTRACK_TO_OPENCV, atol=1e-9)):
                    raise StudyError(f"{self.folder}: camera {name!r} is camera 1, whose frame is the study's world: "
                                     "its new calibration must have identity extrinsics (rebase the rig to it first)")
            model = record.get("distortion_model")
            if clear_distortion:
                new, model = new.with_distortion(None), None
            elif distortion is not None:
                from .calibration import distortion_to_dict

                try:
                    new = distortion.apply_to(new.with_distortion(None))
                except ValueError as exc:
                    raise StudyError(f"{self.folder}: camera {name!r}: {exc}") from None
                model = distortion_to_dict(distortion, name)
            elif camera is not None and current.distortion is not None and new.distortion is None:
                new = new.with_distortion(current.distortion)  # a new geometry keeps the measured distortion
            after = {**before, "camera_json": camera_to_json(new, model)}
            if source:
                after["source"] = str(source)
            tx.write("cameras", (name,), after, stamp=False)
            what = []
            if camera is not None:
                what.append(f"calibration f={new.fx:.1f} px")
            if clear_distortion:
                what.append("distortion removed")
            elif distortion is not None:
                d = new.distortion
                what.append(f"distortion k1={d.k1:.4g} k2={d.k2:.4g} p1={d.p1:.3g} p2={d.p2:.3g} "
                            f"({distortion.warp.method} warp, {distortion.warp.n_beads} beads)")
            tx.note(f"camera {name}: " + (", ".join(what) or "unchanged"))
        return tx.event_id

    def read_frame_undistorted(self, camera: str, frame: int, check_hash: bool = True):
        """``(image, pinhole camera)``: the frame resampled onto the ideal (pinhole) pixel grid -- by
        the measured grid warp when the camera has one (:meth:`set_camera`), else by its
        Brown-Conrady distortion -- and the camera without distortion that goes with it."""
        from recon.distortion import undistort_image

        image = self.read_frame(camera, frame, check_hash=check_hash)
        cam = self.camera(camera)
        model = self.distortion_model(camera)
        if model is not None:
            return undistort_image(image, model.warp), cam.with_distortion(None)
        if cam.distortion is None or cam.distortion.is_identity:
            return image, cam
        return undistort_image(image, cam), cam.with_distortion(None)

    def bones(self) -> list[str]:
        return [r[0] for r in self.conn.execute("SELECT bone FROM models ORDER BY position")]

    def model(self, bone: str) -> dict:
        row = self.conn.execute(
            "SELECT bone, kind, spec, path, sha256, n_vertices, n_faces, landmarks_json, acs_json, acs_method "
            "FROM models WHERE bone = ?", (bone,)).fetchone()
        if row is None:
            raise StudyError(f"{self.folder}: no model for bone {bone!r} (bones: {', '.join(self.bones()) or 'none'})")
        keys = ("bone", "kind", "spec", "path", "sha256", "n_vertices", "n_faces", "landmarks", "acs", "acs_method")
        d = dict(zip(keys, row))
        d["landmarks"] = json.loads(d["landmarks"]) if d["landmarks"] else None
        d["acs"] = None if d["acs"] is None else np.asarray(json.loads(d["acs"]), float)
        return d

    def model_path(self, bone: str) -> Path:
        return self.folder / self.model(bone)["path"]

    def load_model_mesh(self, bone: str):
        from .models import load_mesh

        return load_mesh(self.model_path(bone), name=bone)

    def acs(self, bone: str) -> np.ndarray | None:
        """The bone's anatomical frame (4x4, ACS -> model), or None."""
        return self.model(bone)["acs"]

    def set_acs(self, bone: str, acs, method: str, who: str | None = None) -> int:
        """Replace a bone's anatomical frame (undoable)."""
        acs = np.asarray(acs, float)
        if acs.shape != (4, 4):
            raise StudyError(f"ACS of {bone!r} must be 4x4, got {acs.shape}")
        with self.transaction(f"set ACS {bone}", who) as tx:
            before = tx.read("models", (bone,))
            if before is None:
                raise StudyError(f"{self.folder}: no model for bone {bone!r}")
            tx.write("models", (bone,), {**before, "acs_json": json.dumps(acs.tolist()), "acs_method": method})
            tx.note(f"{bone}: anatomical frame from {method}")
        return tx.event_id

    # -- frames -----------------------------------------------------------------------------
    def frame_path(self, camera: str, frame: int) -> Path:
        row = self.conn.execute("SELECT path FROM frame_files WHERE camera = ? AND idx = ?", (camera, int(frame))).fetchone()
        if row is None:
            self.camera(camera)
            raise StudyError(f"{self.folder}: camera {camera!r} has no frame {frame} (frames 0-{self.n_frames - 1})")
        return self.folder / row[0]

    def read_frame(self, camera: str, frame: int, check_hash: bool = True) -> np.ndarray:
        """The frame's pixels; the file's sha256 is checked against the import's (cheap: one read)."""
        from .images import read_image

        path = self.frame_path(camera, frame)
        if check_hash:
            expected = self.conn.execute("SELECT sha256 FROM frame_files WHERE camera = ? AND idx = ?",
                                         (camera, int(frame))).fetchone()[0]
            data = path.read_bytes() if path.is_file() else None
            if data is None:
                raise StudyIntegrityError(f"{path}: frame file missing")
            if hashlib.sha256(data).hexdigest() != expected:
                raise StudyIntegrityError(f"{path}: content changed since it was imported (sha256 mismatch)")
        return read_image(path)

    def check_files(self, full: bool = True) -> list[str]:
        """Problems with the recorded files (missing, wrong size, sha256 mismatch); empty when all is well."""
        rows = [(p, h, s) for p, h, s in self.conn.execute("SELECT path, sha256, size FROM frame_files")]
        rows += [(p, h, None) for p, h in self.conn.execute("SELECT calibration_file, calibration_sha256 FROM cameras")]
        rows += [(p, h, None) for p, h in self.conn.execute("SELECT path, sha256 FROM models")]
        rows += [(p, h, None) for p, h in self.conn.execute("SELECT path, sha256 FROM meshes")]

        def check(item):
            rel, digest, size = item
            path = self.folder / rel
            try:
                st = path.stat()
            except FileNotFoundError:
                return f"{rel}: missing"
            if size is not None and st.st_size != size:
                return f"{rel}: size {st.st_size} bytes, recorded {size} (changed since import)"
            if full and sha256_file(path) != digest:
                return f"{rel}: content changed since import (sha256 mismatch)"
            return None

        if full and len(rows) > 16:
            with ThreadPoolExecutor(max_workers=max(2, min(8, os.cpu_count() or 2))) as pool:
                results = list(pool.map(check, rows, chunksize=32))
        else:
            results = [check(r) for r in rows]
        return [r for r in results if r]

    def integrity_check(self) -> str:
        """SQLite's ``PRAGMA integrity_check`` (``"ok"`` when the database is sound)."""
        return "; ".join(r[0] for r in self.conn.execute("PRAGMA integrity_check"))

    # -- poses ------------------------------------------------------------------------------
    def _check_frame_bone(self, frame: int, bone: str) -> None:
        if not isinstance(frame, (int, np.integer)) or not 0 <= int(frame) < self.n_frames:
            raise StudyError(f"{self.folder}: no frame {frame} (the study has frames 0-{self.n_frames - 1})")
        if bone not in self.bones():
            raise StudyError(f"{self.folder}: no bone {bone!r} (bones: {', '.join(self.bones()) or 'none'})")

    def save_pose(self, frame: int, bone: str, pose, kind: str = "seed", *, cost: float | None = None,
                  uncertainty: dict | None = None, settings: dict | None = None, source: str | None = None,
                  flagged: bool = False, flag_reason: str | None = None, expected_revision: int | None = None,
                  who: str | None = None) -> int:
        """Store a pose (model -> world) of ``kind`` seed/optimised/reference; returns the new revision.

        ``expected_revision``: the revision of this frame's pose the caller last saw (0 for
        "none yet"); if the stored one differs the write is refused (:class:`StudyConflictError`).
        """
        if kind not in POSE_KINDS:
            raise StudyError(f"pose kind must be one of {', '.join(POSE_KINDS)}, got {kind!r}")
        blob = _matrix_blob(pose)
        with self.transaction(f"save {kind} pose", who) as tx:
            self._write_pose(tx, int(frame), bone, kind, blob, cost, uncertainty, settings, source, flagged,
                             flag_reason, expected_revision)
        return tx.event_id

    def write_pose(self, tx: _Tx, frame: int, bone: str, pose, kind: str = "seed", *, cost: float | None = None,
                   uncertainty: dict | None = None, settings: dict | None = None, source: str | None = None,
                   flagged: bool = False, flag_reason: str | None = None) -> None:
        """Store a pose inside an open :meth:`transaction` (several writes in one undoable event).

        Same fields as :meth:`save_pose`; use it where one user action changes several records
        (a manual seed that drops the optimised pose, a tracked run's frames).
        """
        if kind not in POSE_KINDS:
            raise StudyError(f"pose kind must be one of {', '.join(POSE_KINDS)}, got {kind!r}")
        self._write_pose(tx, int(frame), bone, kind, _matrix_blob(pose), cost, uncertainty, settings, source,
                         flagged, flag_reason)

    def _write_pose(self, tx: _Tx, frame: int, bone: str, kind: str, blob: bytes, cost=None, uncertainty=None,
                    settings=None, source=None, flagged=False, flag_reason=None, expected_revision=None) -> None:
        self._check_frame_bone(frame, bone)
        if expected_revision is not None:
            current = self.conn.execute("SELECT revision, who, at FROM poses WHERE idx = ? AND bone = ? AND kind = ?",
                                        (frame, bone, kind)).fetchone()
            have = current[0] if current else 0
            if have != int(expected_revision):
                by = f" by {current[1]} at {current[2]}" if current else " (it was deleted)"
                raise StudyConflictError(
                    f"frame {frame} {bone} {kind} pose was changed{by} (revision {have}, you had "
                    f"{int(expected_revision)}); reload it and try again")
        row = {"matrix": blob, "cost": None if cost is None else float(cost),
               "uncertainty_json": None if uncertainty is None else json.dumps(uncertainty),
               "settings_json": None if settings is None else json.dumps(settings), "source": source,
               "flagged": int(bool(flagged)), "flag_reason": flag_reason}
        tx.write("poses", (frame, bone, kind), row)
        tx.note(f"frame {frame} {bone} {kind} pose")
        if kind != "reference":
            self._revoke_acceptance(tx, frame, bone)

    def _revoke_acceptance(self, tx: _Tx, frame: int, bone: str) -> None:
        acc = tx.read("accepted", (frame, bone))
        if acc is not None:
            tx.write("accepted", (frame, bone), None)
            tx.note(f"frame {frame} {bone}: acceptance by {acc['who']} revoked (pose changed)")

    def save_poses(self, bone: str, poses: dict, kind: str = "seed", *, source: str | None = None,
                   who: str | None = None, action: str | None = None, undoable: bool = True) -> int:
        """Many poses of one bone in one event: ``{frame: pose}`` (an import, a tracked sequence).

        ``undoable=False`` records the event in the history but keeps it off the undo stack
        (reference poses imported with a study's creation).
        """
        if kind not in POSE_KINDS:
            raise StudyError(f"pose kind must be one of {', '.join(POSE_KINDS)}, got {kind!r}")
        with self.transaction(action or f"save {len(poses)} {kind} poses of {bone}", who, undoable) as tx:
            for frame, pose in poses.items():
                blob = _matrix_blob(pose)
                self._write_pose(tx, int(frame), bone, kind, blob, source=source)
            frames = sorted(int(f) for f in poses)
            tx.summary_parts = [p for p in tx.summary_parts if "revoked" in p]
            tx.summary_parts.insert(0, f"{bone}: {len(frames)} {kind} pose(s), frames {_ranges(frames)}"
                                       + (f" from {source}" if source else ""))
        return tx.event_id

    def modify_pose(self, frame: int, bone: str, func, kind: str = "seed", who: str | None = None) -> Pose:
        """Read-modify-write in one transaction: ``func(current Pose or None) -> new Pose`` (nudges, drags)."""
        with self.transaction(f"modify {kind} pose", who) as tx:
            rec = self.pose(frame, bone, kind)
            new = func(None if rec is None else rec.pose)
            new = new if isinstance(new, Pose) else Pose(np.asarray(new, float))
            self._write_pose(tx, int(frame), bone, kind, _matrix_blob(new))
        return new

    def delete_pose(self, frame: int, bone: str, kind: str = "seed", who: str | None = None) -> int:
        with self.transaction(f"delete {kind} pose", who) as tx:
            self._check_frame_bone(int(frame), bone)
            if tx.write("poses", (int(frame), bone, kind), None) is None:
                raise StudyError(f"frame {frame} {bone} has no {kind} pose to delete")
            tx.note(f"frame {frame} {bone} {kind} pose deleted")
            if kind != "reference":
                self._revoke_acceptance(tx, int(frame), bone)
        return tx.event_id

    _POSE_COLS = ("idx, bone, kind, matrix, cost, uncertainty_json, settings_json, source, flagged, flag_reason, "
                  "revision, who, at")

    @staticmethod
    def _pose_record(row) -> PoseRecord:
        idx, bone, kind, blob, cost, unc, settings, source, flagged, reason, rev, who, at = row
        return PoseRecord(idx, bone, kind, Pose(_blob_matrix(blob)), cost, json.loads(unc) if unc else None,
                          json.loads(settings) if settings else None, source, bool(flagged), reason, rev, who, at)

    def pose(self, frame: int, bone: str, kind: str | None = None) -> PoseRecord | None:
        """A stored pose; ``kind=None`` gives the current one (optimised, else seed)."""
        kinds = ("optimised", "seed") if kind is None else (kind,)
        for k in kinds:
            row = self.conn.execute(f"SELECT {self._POSE_COLS} FROM poses WHERE idx = ? AND bone = ? AND kind = ?",
                                    (int(frame), bone, k)).fetchone()
            if row is not None:
                return self._pose_record(row)
        return None

    def pose_records(self, bone: str | None = None, kind: str | None = None) -> list[PoseRecord]:
        sql, params = f"SELECT {self._POSE_COLS} FROM poses", []
        conds = []
        if bone is not None:
            conds.append("bone = ?")
            params.append(bone)
        if kind is not None:
            conds.append("kind = ?")
            params.append(kind)
        if conds:
            sql += " WHERE " + " AND ".join(conds)
        return [self._pose_record(r) for r in self.conn.execute(sql + " ORDER BY idx, bone, kind", params)]

    def pose_matrices(self, bone: str, kind: str | None = None) -> np.ndarray:
        """(N, 4, 4) poses of one bone for every frame, NaN where there is none; ``kind=None``: current."""
        out = np.full((self.n_frames, 4, 4), np.nan)
        kinds = ("seed", "optimised") if kind is None else (kind,)  # optimised written last: it wins
        for k in kinds:
            for idx, blob in self.conn.execute("SELECT idx, matrix FROM poses WHERE bone = ? AND kind = ?", (bone, k)):
                out[idx] = np.frombuffer(blob, dtype="<f8").reshape(4, 4)
        return out

    # -- acceptance -------------------------------------------------------------------------
    def accept(self, frames, bone: str, who: str | None = None, accept: bool = True) -> int:
        """Accept (or with ``accept=False`` un-accept) frames of a bone; one event. Returns its id.

        Accepting records the current pose (optimised, else seed) and its revision; a frame
        without a pose is an error and nothing is written.
        """
        frames = sorted({int(f) for f in np.atleast_1d(frames)})
        if not frames:
            raise StudyError("no frames given to accept")
        verb = "accept" if accept else "un-accept"
        with self.transaction(f"{verb} {bone}", who) as tx:
            missing = []
            for f in frames:
                self._check_frame_bone(f, bone)
                if accept:
                    rec = self.pose(f, bone)
                    if rec is None:
                        missing.append(f)
                        continue
                    tx.write("accepted", (f, bone), {"pose_kind": rec.kind, "pose_revision": rec.revision})
                else:
                    tx.write("accepted", (f, bone), None)
            if missing:
                raise StudyError(f"{bone}: frame(s) {_ranges(missing)} have no seed or optimised pose to accept; "
                                 "nothing was accepted")
            tx.note(f"{bone}: {verb}ed frame(s) {_ranges(frames)}")
        return tx.event_id

    def unaccept(self, frames, bone: str, who: str | None = None) -> int:
        return self.accept(frames, bone, who, accept=False)

    def accepted(self, bone: str | None = None) -> list[dict]:
        sql = "SELECT idx, bone, pose_kind, pose_revision, who, at FROM accepted"
        rows = self.conn.execute(sql + (" WHERE bone = ?" if bone else "") + " ORDER BY idx, bone",
                                 (bone,) if bone else ()).fetchall()
        return [dict(zip(("frame", "bone", "pose_kind", "pose_revision", "who", "at"), r)) for r in rows]

    def accepted_frames(self, bone: str) -> list[int]:
        return [r[0] for r in self.conn.execute("SELECT idx FROM accepted WHERE bone = ? ORDER BY idx", (bone,))]

    # -- contours and notes -----------------------------------------------------------------
    def set_contour(self, frame: int, camera: str, bone: str, polylines, *, expected_revision: int | None = None,
                    who: str | None = None) -> int:
        """User contour of a bone in one camera: a list of polylines, each (K, 2) pixels (x right, y down).

        An empty list deletes the contour.
        """
        self.camera(camera)
        lines = []
        for i, pl in enumerate(polylines):
            a = np.asarray(pl, dtype=float)
            if a.ndim != 2 or a.shape[1] != 2 or not np.all(np.isfinite(a)):
                raise StudyError(f"contour polyline {i} must be finite (K, 2) pixel coordinates, got shape {a.shape}")
            lines.append(a.tolist())
        with self.transaction("edit contour", who) as tx:
            self._check_frame_bone(int(frame), bone)
            if expected_revision is not None:
                cur = tx.read("contours", (int(frame), camera, bone))
                have = cur["revision"] if cur else 0
                if have != int(expected_revision):
                    raise StudyConflictError(f"frame {frame} {camera} {bone} contour was changed by "
                                             f"{cur['who'] if cur else 'someone'} (revision {have}, you had "
                                             f"{expected_revision}); reload it and try again")
            tx.write("contours", (int(frame), camera, bone), {"polylines_json": json.dumps(lines)} if lines else None)
            tx.note(f"frame {frame} {camera} {bone} contour: {len(lines)} polyline(s), "
                    f"{sum(len(p) for p in lines)} point(s)")
        return tx.event_id

    def contour(self, frame: int, camera: str, bone: str) -> list[np.ndarray]:
        row = self.conn.execute("SELECT polylines_json FROM contours WHERE idx = ? AND camera = ? AND bone = ?",
                                (int(frame), camera, bone)).fetchone()
        return [] if row is None else [np.asarray(p, float).reshape(-1, 2) for p in json.loads(row[0])]

    def set_note(self, frame: int, text: str, bone: str | None = None, who: str | None = None) -> int:
        """A note on a frame (``bone=None``) or on one bone in it; empty text deletes it."""
        with self.transaction("edit note", who) as tx:
            if bone:
                self._check_frame_bone(int(frame), bone)
            elif not 0 <= int(frame) < self.n_frames:
                raise StudyError(f"{self.folder}: no frame {frame}")
            tx.write("notes", (int(frame), bone or ""), {"text": text} if text else None)
            tx.note(f"frame {frame}{' ' + bone if bone else ''} note")
        return tx.event_id

    def notes(self) -> list[dict]:
        rows = self.conn.execute("SELECT idx, bone, text, who, at FROM notes ORDER BY idx, bone").fetchall()
        return [dict(zip(("frame", "bone", "text", "who", "at"), r)) for r in rows]

    # -- shape results and meshes -----------------------------------------------------------
    def add_shape_result(self, bone: str, method: str, parameters, *, cost: float | None = None,
                         settings: dict | None = None, frames=None, mesh=None, mesh_role: str = "reconstructed",
                         who: str | None = None) -> int:
        """Store shape parameters (and optionally the reconstructed :class:`SurfaceMesh`); returns the result id."""
        from .models import save_mesh

        params = np.asarray(parameters, float).reshape(-1).tolist()
        mesh_file = None
        with self.transaction(f"shape result {bone}", who) as tx:
            sid = int(self.conn.execute("SELECT coalesce(max(id), 0) + 1 FROM shape_results").fetchone()[0])
            tx.write("shape_results", (sid,), {
                "bone": bone, "method": method, "parameters_json": json.dumps(params),
                "cost": None if cost is None else float(cost), "settings_json": json.dumps(settings) if settings else None,
                "frames_json": json.dumps(sorted(int(f) for f in frames)) if frames is not None else None})
            tx.note(f"{bone}: {method} shape result #{sid} ({len(params)} parameters)")
            if mesh is not None:
                mid = int(self.conn.execute("SELECT coalesce(max(id), 0) + 1 FROM meshes").fetchone()[0])
                rel = f"meshes/{_safe(bone)}_{mesh_role}_{mid}.ply"
                mesh_file = self.folder / rel
                save_mesh(mesh_file, mesh)
                tx.write("meshes", (mid,), {"bone": bone, "role": mesh_role, "path": rel,
                                             "sha256": sha256_file(mesh_file), "n_vertices": int(mesh.n_vertices),
                                             "shape_result_id": sid})
                tx.note(f"mesh #{mid} {rel}")
        return sid

    def shape_results(self, bone: str | None = None) -> list[dict]:
        sql = "SELECT id, bone, method, parameters_json, cost, settings_json, frames_json, who, at FROM shape_results"
        rows = self.conn.execute(sql + (" WHERE bone = ?" if bone else "") + " ORDER BY id", (bone,) if bone else ())
        out = []
        for r in rows:
            d = dict(zip(("id", "bone", "method", "parameters", "cost", "settings", "frames", "who", "at"), r))
            for k in ("parameters", "settings", "frames"):
                d[k] = json.loads(d[k]) if d[k] else None
            out.append(d)
        return out

    def meshes(self, bone: str | None = None) -> list[dict]:
        sql = "SELECT id, bone, role, path, sha256, n_vertices, shape_result_id, who, at FROM meshes"
        rows = self.conn.execute(sql + (" WHERE bone = ?" if bone else "") + " ORDER BY id", (bone,) if bone else ())
        return [dict(zip(("id", "bone", "role", "path", "sha256", "n_vertices", "shape_result_id", "who", "at"), r))
                for r in rows]

    # -- status -----------------------------------------------------------------------------
    def frame_status(self, bone: str) -> dict[str, np.ndarray]:
        """Per frame booleans ``seeded``, ``optimised``, ``accepted``, ``flagged`` and ``reference`` (status strip)."""
        n = self.n_frames
        out = {k: np.zeros(n, bool) for k in ("seeded", "optimised", "accepted", "flagged", "reference")}
        for idx, kind, flagged in self.conn.execute("SELECT idx, kind, flagged FROM poses WHERE bone = ?", (bone,)):
            out[{"seed": "seeded", "optimised": "optimised", "reference": "reference"}[kind]][idx] = True
            if kind == "optimised" and flagged:
                out["flagged"][idx] = True
        for (idx,) in self.conn.execute("SELECT idx FROM accepted WHERE bone = ?", (bone,)):
            out["accepted"][idx] = True
        return out

    # -- history ----------------------------------------------------------------------------
    def history(self, limit: int | None = None, include_changes: bool = False) -> list[Event]:
        """The audit view, newest first: what changed, who, when; 'do' events say applied/undone."""
        sql = ("SELECT id, at, who, kind, action, summary, ref, undoable" + (", changes_json" if include_changes else "")
               + " FROM events ORDER BY id DESC" + (f" LIMIT {int(limit)}" if limit else ""))
        undone = self._undone_ids()
        out = []
        for row in self.conn.execute(sql):
            changes = [_Change.from_json(c) for c in json.loads(row[8])] if include_changes else []
            state = ("undone" if row[0] in undone else "applied") if row[3] == "do" else ""
            out.append(Event(row[0], row[1], row[2], row[3], row[4], row[5], row[6], bool(row[7]), changes, state))
        return out

    def _undone_ids(self) -> set[int]:
        counts: dict[int, int] = {}
        for ref, kind in self.conn.execute("SELECT ref, kind FROM events WHERE kind IN ('undo', 'redo')"):
            counts[ref] = counts.get(ref, 0) + (1 if kind == "undo" else -1)
        return {k for k, v in counts.items() if v > 0}

    def _undo_target(self) -> int | None:
        row = self.conn.execute(
            "SELECT e.id FROM events e WHERE e.kind = 'do' AND e.undoable = 1 AND "
            "(SELECT count(*) FROM events u WHERE u.ref = e.id AND u.kind = 'undo') = "
            "(SELECT count(*) FROM events r WHERE r.ref = e.id AND r.kind = 'redo') "
            "ORDER BY e.id DESC LIMIT 1").fetchone()
        return None if row is None else int(row[0])

    def _redo_target(self) -> int | None:
        row = self.conn.execute(
            "SELECT u.ref FROM events u WHERE u.kind = 'undo' "
            "AND u.id > (SELECT coalesce(max(id), 0) FROM events WHERE kind = 'do') "
            "AND NOT EXISTS (SELECT 1 FROM events r WHERE r.kind = 'redo' AND r.ref = u.ref AND r.id > u.id) "
            "ORDER BY u.id DESC LIMIT 1").fetchone()
        return None if row is None else int(row[0])

    def undo(self, who: str | None = None) -> Event | None:
        """Undo the latest applied change (by anyone); returns the undone event, or None if nothing to undo."""
        return self._undo_redo("undo", who)

    def redo(self, who: str | None = None) -> Event | None:
        """Redo the latest undone change, if nothing new was done since; returns it, or None."""
        return self._undo_redo("redo", who)

    def _undo_redo(self, kind: str, who: str | None) -> Event | None:
        with self._lock():
            target = self._undo_target() if kind == "undo" else self._redo_target()
            if target is None:
                return None
            row = self.conn.execute("SELECT id, at, who, kind, action, summary, ref, undoable, changes_json "
                                    "FROM events WHERE id = ?", (target,)).fetchone()
            changes = [_Change.from_json(c) for c in json.loads(row[8])]
            tx = _Tx(self, f"{kind} #{target}", current_user(who) if who else self.user)
            sequence = reversed(changes) if kind == "undo" else changes
            for ch in sequence:
                want, restore = (ch.after, ch.before) if kind == "undo" else (ch.before, ch.after)
                current = self._read_row(ch.table, ch.key)
                if _content(current) != _content(want):
                    by = f" (now revision {current['revision']} by {current['who']})" if current and "who" in current else ""
                    raise StudyConflictError(
                        f"cannot {kind} event #{target} ({row[5]}): {ch.table} {list(ch.key)} was changed since{by}")
                if restore is not None and "revision" in _TABLES[ch.table][1]:
                    restore = {**restore, "revision": tx.event_id}
                self._apply_row(ch.table, ch.key, restore)
                tx.changes.append(_Change(ch.table, ch.key, current, restore))
            tx.note(f"{kind}: {row[5]}")
            self._append_event(tx, kind, target, False)
        return Event(row[0], row[1], row[2], row[3], row[4], row[5], row[6], bool(row[7]), changes,
                     "undone" if kind == "undo" else "applied")

    # -- summary ----------------------------------------------------------------------------
    def summary(self) -> dict:
        """What the study holds (for ``fluorokin session info``)."""
        cams = []
        for name, native, fmt, cal in self.conn.execute(
                "SELECT name, native, calibration_format, calibration_file FROM cameras ORDER BY position"):
            cam = self.camera(name)
            n = self.conn.execute("SELECT count(*) FROM frame_files WHERE camera = ?", (name,)).fetchone()[0]
            d = cam.distortion
            cams.append({"name": name, "frames": n, "image_size": [cam.width, cam.height], "calibration": cal,
                         "calibration_format": fmt, "pose_frame": native,
                         "distortion": None if d is None or d.is_identity else [d.k1, d.k2, d.p1, d.p2, d.k3]})
        bones = []
        for bone in self.bones():
            m = self.model(bone)
            st = self.frame_status(bone)
            bones.append({"bone": bone, "model": m["spec"], "kind": m["kind"], "file": m["path"],
                          "vertices": m["n_vertices"], "acs": m["acs_method"] or "none",
                          **{k: int(v.sum()) for k, v in st.items()}})
        numbers = self.frame_numbers()
        return {
            "study": str(self.folder), "name": self.name, "side": self.side, "schema_version": self.schema_version,
            "revision": self.revision, "frames": self.n_frames,
            "frame_numbers": _ranges(numbers.tolist()) if len(numbers) else "",
            "cameras": cams, "bones": bones,
            "contours": int(self.conn.execute("SELECT count(*) FROM contours").fetchone()[0]),
            "notes": int(self.conn.execute("SELECT count(*) FROM notes").fetchone()[0]),
            "shape_results": int(self.conn.execute("SELECT count(*) FROM shape_results").fetchone()[0]),
            "meshes": int(self.conn.execute("SELECT count(*) FROM meshes").fetchone()[0]),
            "events": int(self.conn.execute("SELECT count(*) FROM events").fetchone()[0]),
            "can_undo": self._undo_target() is not None, "can_redo": self._redo_target() is not None,
            "problems": list(self.problems),
        }


def _split_sql(script: str) -> list[str]:
    """Statements of a script; trigger bodies (BEGIN ... END;) stay whole."""
    out, buf = [], []
    for line in script.strip().splitlines():
        buf.append(line)
        text = "\n".join(buf).strip()
        if text.endswith(";") and (text.upper().count("BEGIN") == text.upper().count("END;")):
            out.append(text)
            buf = []
    if "\n".join(buf).strip():
        out.append("\n".join(buf).strip())
    return out


def _ranges(values) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8'."""
    v = sorted(set(int(x) for x in values))
    if not v:
        return ""
    parts, start, prev = [], v[0], v[0]
    for x in v[1:] + [None]:
        if x is not None and x == prev + 1:
            prev = x
            continue
        parts.append(f"{start}-{prev}" if prev > start else f"{start}")
        if x is not None:
            start = prev = x
    return ",".join(parts)


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


def parse_frame_ranges(text: str, n_frames: int | None = None) -> list[int]:
    """``"0-10,12"`` -> [0, ..., 10, 12]; ``"all"`` -> every frame (needs ``n_frames``)."""
    text = str(text).strip()
    if text.lower() == "all":
        if n_frames is None:
            raise StudyError("'all' frames needs the number of frames")
        return list(range(n_frames))
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            a, b = (int(x) for x in part.split("-", 1)) if "-" in part else (int(part), int(part))
        except ValueError:
            raise StudyError(f"frames {text!r}: {part!r} is not a frame number or a range like 0-10") from None
        if b < a:
            raise StudyError(f"frames {text!r}: range {part!r} runs backwards")
        out.extend(range(a, b + 1))
    if not out:
        raise StudyError(f"frames {text!r}: no frames given")
    bad = [f for f in out if f < 0 or (n_frames is not None and f >= n_frames)]
    if bad:
        limit = f" (the study has frames 0-{n_frames - 1})" if n_frames is not None else ""
        raise StudyError(f"frames {text!r}: frame(s) {_ranges(bad)} do not exist{limit}")
    return sorted(set(out))
