"""Benchmarks of the engine on this machine (``fluorokin bench render``).

:func:`bench_render` times :mod:`recon.render` on a ~10k-face femur at 640x480 and
returns a JSON-ready report; :func:`format_table` prints it, :func:`write_report`
saves it. No network: the bone-population femur is used only when the population
wheel is already in ``assets/cache/``; otherwise a synthetic femur-like stand-in.
"""

from __future__ import annotations

import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from recon import render
from recon.camera import Camera
from recon.mesh import SurfaceMesh
from recon.pose import Pose

from .atomic import atomic_write_text

__all__ = ["RENDER_TARGETS_MS", "synthetic_femur", "bench_render", "format_table", "write_report"]

#: Median targets (ms) for a 10k-face femur at 640x480 on a 2-core machine. The depth image
#: has no target in the design notes; it does the same work as the thickness image.
RENDER_TARGETS_MS = {
    "occluding_contour": 0.15,
    "silhouette_mask": 3.0,
    "depth_image": 5.0,
    "thickness_image": 5.0,
}


def synthetic_femur(n_around: int = 64, n_along: int = 79, length_mm: float = 400.0) -> SurfaceMesh:
    """A closed, outward-wound, femur-like surface (about ``2 * n_around * n_along`` faces).

    The long axis is model +y (distal end at y = 0, as in the ISB frame: y superior);
    x is anterior, z lateral. A shaft about 28 mm across widens into a head (about 46 mm)
    proximally and into a 80 x 60 mm two-lobed distal end with a posterior intercondylar
    notch (a non-convex cross-section, so some views have internal contours). The default
    gives 10 112 faces.
    """
    s = 0.5 * (1.0 - np.cos(np.linspace(0.0, np.pi, n_along + 2)[1:-1]))  # denser near the ends
    theta = np.linspace(0.0, 2.0 * np.pi, n_around, endpoint=False)
    y = s * length_mm
    end = np.minimum(s, 1.0 - s) / 0.04  # round caps over the last 4 % at each end
    cap = np.sqrt(1.0 - (1.0 - np.minimum(end, 1.0)) ** 2)
    distal = np.exp(-(((s - 0.05) / 0.06) ** 2))
    head = np.exp(-(((s - 0.93) / 0.05) ** 2))
    radius = (14.0 + 21.0 * distal + 9.0 * head) * cap
    elong = 0.28 * distal  # mediolateral widening of the condyles
    notch = 0.30 * distal  # posterior intercondylar notch
    t = theta[None, :]
    r = radius[:, None] * (1.0 + elong[:, None] * np.cos(2.0 * t)) * (
        1.0 - notch[:, None] * np.exp(-(((t - np.pi) / 0.45) ** 2))
    )
    ring = np.stack([r * np.cos(t), np.broadcast_to(y[:, None], r.shape), r * np.sin(t)], axis=-1).reshape(-1, 3)
    vertices = np.concatenate([ring, [[0.0, 0.0, 0.0], [0.0, length_mm, 0.0]]])
    bottom, top = len(ring), len(ring) + 1
    k = np.arange(n_around)
    k1 = (k + 1) % n_around
    faces = []
    for i in range(n_along - 1):
        a, b = i * n_around + k, i * n_around + k1
        c, d = (i + 1) * n_around + k, (i + 1) * n_around + k1
        faces += [np.stack([a, c, b], 1), np.stack([b, c, d], 1)]
    faces.append(np.stack([np.full(n_around, bottom), k, k1], 1))
    last = (n_along - 1) * n_around
    faces.append(np.stack([np.full(n_around, top), last + k1, last + k], 1))
    faces = np.concatenate(faces)
    mesh = SurfaceMesh(vertices, faces, name="synthetic femur")
    if mesh.volume_mm3 < 0:
        mesh = SurfaceMesh(vertices, faces[:, ::-1], name="synthetic femur")
    return mesh


def _population_femur() -> tuple[SurfaceMesh | None, str]:
    """The population's mean right femur if its wheel is already cached (never downloads),
    else ``(None, why not)``."""
    try:
        from sessions import population

        wheel = population.default_cache_dir() / population.WHEEL_NAME
        if not wheel.is_file():
            return None, f"the population wheel is not cached ({wheel})"
        return population.load_population(("femur",), side="right")["femur"].mean_mesh(), ""
    except Exception as exc:  # a benchmark falls back rather than fails; the report says why
        return None, f"the population could not be read ({type(exc).__name__}: {exc})"


def _bench_scene(mesh: SurfaceMesh, width: int, height: int) -> tuple[Pose, Camera]:
    """A camera and a pose that put the bone ~1000 mm from the source, as a knee view sees a
    femur: the distal part fills much of the image, the shaft runs out of it (so clipping
    is exercised too). The long axis is the bounding box's longest side, distal at its low end."""
    from scipy.spatial.transform import Rotation

    lo, hi = mesh.bounding_box_mm
    extent = hi - lo
    axis_index = int(np.argmax(extent))
    long_axis = np.eye(3)[axis_index]
    centre = 0.5 * (lo + hi)
    centre[axis_index] = lo[axis_index] + 0.3 * extent[axis_index]  # look at the distal third
    distance = 1000.0
    # focal length so that the whole bone would span 1.2 image diagonals
    f = 1.2 * np.hypot(width, height) * distance / float(extent[axis_index])
    camera = Camera(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0, name="bench")
    # long axis onto the image diagonal (x right, y down), tilted 20 deg out of the image plane,
    # then turned 30 deg about itself to show the condyles obliquely
    diagonal = np.array([-width, -height, 0.0]) / np.hypot(width, height)
    tilt = np.radians(20.0)
    target = np.cos(tilt) * diagonal + np.array([0.0, 0.0, np.sin(tilt)])
    rot, _ = Rotation.align_vectors([target], [long_axis])
    r = (Rotation.from_rotvec(target * np.radians(30.0)) * rot).as_matrix()
    pose = Pose.from_rt(r, np.array([0.0, 0.0, distance]) - r @ centre)
    return pose, camera


def time_ms(fn, runs: int) -> np.ndarray:
    """Wall-clock times (ms) of ``runs`` calls of ``fn``."""
    times = np.empty(runs)
    for k in range(runs):
        t0 = time.perf_counter()
        fn()
        times[k] = (time.perf_counter() - t0) * 1e3
    return times


def _versions() -> dict:
    import cv2
    import numba
    import scipy
    import trimesh

    return {"numpy": np.__version__, "numba": numba.__version__, "scipy": scipy.__version__,
            "opencv": cv2.__version__, "trimesh": trimesh.__version__, "python": platform.python_version()}


def bench_render(runs: int = 20, width: int = 640, height: int = 480, use_population: bool = True) -> dict:
    """Time the renderers on a ~10k-face femur; returns a JSON-ready report.

    Times (ms: median, 90th percentile, minimum over ``runs`` calls, after a warm-up that
    includes numba compilation or cache loading) of :func:`recon.render.occluding_contour`,
    :func:`~recon.render.silhouette_mask`, :func:`~recon.render.depth_image` and
    :func:`~recon.render.thickness_image`, compared with :data:`RENDER_TARGETS_MS`.
    The mesh is the population's mean right femur when ``use_population`` and its wheel is
    already cached, else :func:`synthetic_femur`; ``report["mesh"]["source"]`` says which.
    """
    runs = int(runs)
    if runs < 1:
        raise ValueError(f"runs must be at least 1, got {runs}")
    mesh, why_not = _population_femur() if use_population else (None, "not asked for")
    source = "bone population: mean right femur (articulated-ssm 0.2.0, cached wheel)"
    if mesh is None:
        mesh = synthetic_femur()
        source = f"synthetic femur-like stand-in (sessions.bench.synthetic_femur): {why_not}"
    pose, camera = _bench_scene(mesh, int(width), int(height))

    tasks = {
        "occluding_contour": lambda: render.occluding_contour(mesh, pose, camera),
        "silhouette_mask": lambda: render.silhouette_mask(mesh, pose, camera),
        "depth_image": lambda: render.depth_image(mesh, pose, camera),
        "thickness_image": lambda: render.thickness_image(mesh, pose, camera),
    }
    t0 = time.perf_counter()
    for fn in tasks.values():  # compile (or load the numba cache) and fill the per-mesh caches
        fn()
    warmup_s = time.perf_counter() - t0
    for fn in tasks.values():
        time_ms(fn, 3)

    results = {}
    for name, fn in tasks.items():
        results[name] = timing_stats(time_ms(fn, runs), RENDER_TARGETS_MS[name])
    mask = render.silhouette_mask(mesh, pose, camera)
    contour = render.occluding_contour(mesh, pose, camera)
    return {
        "benchmark": "render",
        "machine": {"cpu_count": os.cpu_count(), "platform": platform.platform(),
                    "processor": platform.processor() or platform.machine()},
        "library_versions": _versions(),
        "mesh": {"name": mesh.name, "source": source, "faces": int(mesh.n_faces),
                 "vertices": int(mesh.n_vertices), "contour_edges": int(len(contour.edges)),
                 "image_coverage": float(mask.mean())},
        "image_size": [int(width), int(height)],
        "runs": runs,
        "warmup_s": warmup_s,
        "results": results,
    }


def format_table(report: dict) -> str:
    """A fixed-width text table of a :func:`bench_render` report."""
    mesh, machine = report["mesh"], report["machine"]
    width, height = report["image_size"]
    header = [
        f"render benchmark: {mesh['name']}, {mesh['faces']} faces, covering {100 * mesh['image_coverage']:.0f} % "
        "of the image",
        f"mesh: {mesh.get('source', '')}",
        f"image {width}x{height}, {report['runs']} runs, {machine['cpu_count']} CPUs, {machine['platform']}",
    ]
    return results_table(report, header, first_column="function")


def results_table(report: dict, header: list[str], first_column: str = "operation") -> str:
    """The timing table every benchmark prints: header lines, one row per result, library versions.

    ``report["results"]`` maps a name to ``{median_ms, p90_ms, min_ms, target_ms, meets_target}``;
    a ``None`` target prints as a dash (measured, not gated).
    """
    rows = []
    for name, r in report["results"].items():
        ok = "-" if r["meets_target"] is None else ("yes" if r["meets_target"] else "NO")
        target = "" if r["target_ms"] is None else f"{r['target_ms']:.2f}"
        rows.append((name, f"{r['median_ms']:.3f}", f"{r['p90_ms']:.3f}", f"{r['min_ms']:.3f}", target, ok))
    titles = (first_column, "median ms", "p90 ms", "min ms", "target ms", "ok")
    # columns as wide as their widest entry (a minutes-long run must not run into its neighbour)
    widths = [max(len(t), *(len(row[i]) for row in rows)) if rows else len(t) for i, t in enumerate(titles)]
    widths[0] = max(widths[0], 19)

    def line(cells):
        return (f"{cells[0]:<{widths[0]}}" + "".join(f"  {c:>{w}}" for c, w in zip(cells[1:5], widths[1:5]))
                + f"  {cells[5]}")

    lines = header + ["", line(titles), "-" * len(line(titles))] + [line(row) for row in rows]
    lines += ["", ", ".join(f"{k} {v}" for k, v in report["library_versions"].items())]
    return "\n".join(lines)


def timing_stats(times_ms: np.ndarray, target_ms: float | None) -> dict:
    """One row of a benchmark's ``results``: median, p90, min (ms) and the target check (None: not gated)."""
    median = float(np.median(times_ms))
    return {"median_ms": median, "p90_ms": float(np.percentile(times_ms, 90)), "min_ms": float(np.min(times_ms)),
            "target_ms": target_ms, "meets_target": None if target_ms is None else bool(median <= target_ms)}


def write_report(report: dict, path) -> Path:
    """Write the report as indented JSON (atomically); returns the path."""
    return atomic_write_text(Path(path), json.dumps(report, indent=2) + "\n")
