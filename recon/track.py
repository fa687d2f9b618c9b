"""Sequence tracking: single-frame registration repeated along the frames, each seeded from its neighbour.

:func:`track_sequence` walks ``frames`` in the order given (forward or backward from a
start frame). The first frame starts from ``init``; every later frame starts from the
previous frame's result (``predict="previous"``: the safe predictor at fluoroscopy frame
rates), or that result moved once more by the last frame-to-frame motion
(``predict="velocity"``: follows fast smooth motion such as a sparsely sampled deep knee
bend, overshoots by one step at turning points). Each frame
is registered by ``register`` -- by default :func:`recon.register.register_frame` -- so
tracking reports progress and honours cancellation exactly like one frame does
(:mod:`recon.progress`): the callback sees every iteration of every frame, with the
stage prefixed by ``"frame F (k/n)"``; a set cancel token stops within one iteration
and raises :class:`~recon.progress.Cancelled` whose ``partial`` is the dict of frames
finished so far.

``seed_for(frame)`` may return a pose dict to use instead of the previous result (for
frames the analyst has accepted or seeded: tracking then carries on from the analyst's
pose), or ``None``. ``skip(frame)`` may return True for frames that must not be
re-registered (accepted frames): their ``seed_for`` pose is passed on unchanged.
``on_frame(frame, result)`` is called after each frame (store the result there, so a
cancelled run keeps what it finished).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from dataclasses import replace

import numpy as np

from .pose import Pose
from .progress import Cancelled, CancelToken, Progress, ProgressCallback, check_cancelled

__all__ = ["track_sequence"]


def track_sequence(
    meshes: Mapping,
    views_for: Callable[[int], list],
    frames: Iterable[int],
    init: Mapping[str, Pose],
    *,
    options=None,
    register: Callable | None = None,
    seed_for: Callable[[int], Mapping[str, Pose] | None] | None = None,
    skip: Callable[[int], bool] | None = None,
    on_frame: Callable[[int, object], None] | None = None,
    callback: ProgressCallback | None = None,
    cancel: CancelToken | None = None,
    predict: str = "previous",
) -> dict:
    """Register ``frames`` one after another; returns ``{frame: RegistrationResult}``.

    ``views_for(frame)`` gives the frame's evidence (one :class:`recon.costs.FrameEvidence`
    per camera). Skipped frames are not in the returned dict.
    """
    if register is None:
        from .register import register_frame as register
    if predict not in ("previous", "velocity"):
        raise ValueError(f"predict must be 'previous' or 'velocity', got {predict!r}")
    frames = [int(f) for f in frames]
    results: dict = {}
    current = {name: (p if isinstance(p, Pose) else Pose(p)) for name, p in init.items()}
    before: dict | None = None   # the pose one frame before `current` (for the velocity prediction)
    iteration_base = 0
    for k, frame in enumerate(frames):
        check_cancelled(cancel, dict(results))
        seeded = seed_for(frame) if seed_for is not None else None
        if seeded:
            current = {**current, **{n: p for n, p in seeded.items() if n in current}}
            before = None
        start = dict(current)
        if predict == "velocity" and before is not None:
            # constant velocity: apply the last frame-to-frame motion once more (world frame)
            start = {n: Pose(current[n].matrix @ np.linalg.inv(before[n].matrix) @ current[n].matrix)
                     if n in before else current[n] for n in current}
        if skip is not None and skip(frame):
            continue
        label = f"frame {frame} ({k + 1}/{len(frames)})"

        def relay(progress: Progress, _label=label, _base=iteration_base) -> None:
            if callback is not None:
                callback(replace(progress, iteration=_base + progress.iteration,
                                 stage=f"{_label} {progress.stage}".strip()))

        try:
            result = register(meshes, views_for(frame), start, options=options, callback=relay, cancel=cancel)
        except Cancelled:
            raise Cancelled("tracking cancelled", dict(results)) from None
        iteration_base += int(getattr(result, "iterations", 0))
        results[frame] = result
        before = current
        current = {n: result.poses[n] for n in current if n in result.poses}
        if on_frame is not None:
            on_frame(frame, result)
    return results
