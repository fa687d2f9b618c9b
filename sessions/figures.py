"""Figures for the documentation, made from the procedural knee phantom (:mod:`recon.phantom`).

Nothing here touches the bone population (it has no licence): the README picture is of our
own geometry. Regenerate it with::

    python -m sessions.figures            # writes docs/synthetic_frame.png
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from recon.motion import deep_knee_bend
from recon.overlay import draw_overlay, to_display_rgb
from recon.phantom import phantom_knee
from recon.synth import FluoroscopeSettings, SynthSettings, fluoroscope_cameras, synth_bone, synthesize_knee

from .atomic import atomic_write_bytes

__all__ = ["README_FIGURE", "readme_figure", "write_readme_figure"]

#: Where the README expects the figure, relative to the repository root.
README_FIGURE = Path("docs") / "synthetic_frame.png"

_FRAMES = 3   # a deep knee bend 0 -> 120 deg in 3 frames: the middle one is at 60 deg
_FRAME = 1
_SEED = 0
#: The knee centre this far above the principal ray, so that the joint line is near the image's middle.
_KNEE_RAISE_MM = 20.0


def readme_figure(*, width: int = 640, height: int = 480, seed: int = _SEED, knee=None) -> np.ndarray:
    """uint8 RGB ``(height, 2 * width, 3)``: one single-plane deep-knee-bend frame of the phantom at
    60 deg flexion (the middle frame of :func:`recon.motion.deep_knee_bend`'s default 0 -> 120 deg
    bend in 3 frames, the knee raised 20 mm in the view) with the default synthetic settings (soft
    tissue, blur, quantum noise, edge enhancement) on the default fluoroscope, and beside it the
    same frame with the projected occluding contours of the femur and the tibia
    (:func:`recon.overlay.draw_overlay`). ``knee``: a :func:`recon.phantom.phantom_knee` to reuse
    (built here if None)."""
    knee = phantom_knee() if knee is None else knee
    rig = FluoroscopeSettings(width=int(width), height=int(height))
    camera = fluoroscope_cameras(1, rig)[0]
    settings = SynthSettings()
    knee_position = (0.0, -_KNEE_RAISE_MM, rig.source_to_knee_mm)  # camera 1's y points down
    motion = deep_knee_bend(knee, _FRAMES, seed=seed, knee_position_mm=knee_position)
    poses = motion.poses(_FRAME)
    bones = {name: synth_bone(mesh, settings) for name, mesh in knee.meshes().items()}
    frame = synthesize_knee(knee, bones, poses, camera, settings, rng=np.random.default_rng([seed, _FRAME])).image
    models = [("femur", knee.femur, poses["femur"]), ("tibia", knee.tibia, poses["tibia"])]
    overlay = draw_overlay(frame, camera, models)
    return np.hstack([to_display_rgb(frame), overlay])


def write_readme_figure(path=None, **kwargs) -> Path:
    """Write :func:`readme_figure` as a PNG (default: ``docs/synthetic_frame.png`` in this repository)
    and return its path. Keyword arguments go to :func:`readme_figure`."""
    if path is None:
        path = Path(__file__).resolve().parents[1] / README_FIGURE
    path = Path(path)
    rgb = readme_figure(**kwargs)
    ok, data = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_PNG_COMPRESSION, 9])
    if not ok:  # pragma: no cover - OpenCV always encodes uint8 RGB
        raise RuntimeError("could not encode the figure as PNG")
    return atomic_write_bytes(path, data.tobytes())


if __name__ == "__main__":  # pragma: no cover
    print(write_readme_figure())
