"""One progress protocol for every optimiser: a callback per iteration, a flag to cancel.

Every optimiser in :mod:`recon` (registration of one frame, tracking, shape fitting)
takes two optional keyword arguments:

``callback``
    ``callback(progress: Progress) -> None``, called once per iteration with the
    current estimate. It runs in the optimiser's thread and should be quick (the
    viewer copies what it needs and pushes at <= 30 Hz).
``cancel``
    A :class:`CancelToken`. The optimiser checks it at the start of every iteration
    and, when it is set, stops by raising :class:`Cancelled`. The exception carries
    the best result found so far in ``partial`` (its ``cancelled`` attribute is
    ``True``), so a caller that wants "stop and keep what you have" catches it and
    uses ``exc.partial``.

:class:`ProgressLog` is a ready-made callback that keeps every report (tests, CLI).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .pose import Pose

__all__ = ["Progress", "ProgressCallback", "CancelToken", "Cancelled", "ProgressLog", "check_cancelled"]


@dataclass(frozen=True)
class Progress:
    """One iteration of an optimiser.

    Attributes
    ----------
    iteration : running count of iterations since the optimiser was called (all stages
        and starts together), starting at 1.
    poses : current pose of every bone, model -> world (camera 1), by bone name.
    cost : the value being minimised at this iteration (dimensionless; see the cost terms).
    terms : the weighted cost terms that make up ``cost``, by name (e.g. ``{"edge": 0.04}``).
    shape_params : shape-model parameters by bone when shape is optimised, else ``None``.
    stage : a short label of the current stage, e.g. ``"lm start 1/4 trunc 10px"``.
    """

    iteration: int
    poses: dict[str, Pose]
    cost: float
    terms: dict[str, float] = field(default_factory=dict)
    shape_params: dict | None = None
    stage: str = ""


ProgressCallback = Callable[[Progress], None]


class Cancelled(Exception):
    """Raised by an optimiser that saw its :class:`CancelToken` set.

    ``partial`` holds the best result so far (or ``None`` if nothing was evaluated yet).
    """

    def __init__(self, message: str = "cancelled", partial: Any = None):
        super().__init__(message)
        self.partial = partial


class CancelToken:
    """A thread-safe cancel flag (a :class:`threading.Event`)."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def cancel(self) -> None:
        """Ask the optimiser to stop at its next iteration."""
        self._event.set()

    def reset(self) -> None:
        self._event.clear()

    @property
    def cancelled(self) -> bool:
        return self._event.is_set()


def check_cancelled(cancel: CancelToken | None, partial: Any = None) -> None:
    """Raise :class:`Cancelled` (carrying ``partial``) when ``cancel`` is set."""
    if cancel is not None and cancel.cancelled:
        raise Cancelled("cancelled", partial)


class ProgressLog:
    """A callback that records every :class:`Progress` (optionally forwarding it)."""

    def __init__(self, forward: ProgressCallback | None = None) -> None:
        self.reports: list[Progress] = []
        self._forward = forward

    def __call__(self, progress: Progress) -> None:
        self.reports.append(progress)
        if self._forward is not None:
            self._forward(progress)

    def __len__(self) -> int:
        return len(self.reports)

    @property
    def costs(self) -> list[float]:
        return [p.cost for p in self.reports]
