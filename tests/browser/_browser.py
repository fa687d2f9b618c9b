"""Helpers of the browser tests (screen geometry, waiting)."""

from __future__ import annotations

import socket
import time

import numpy as np


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout: float = 20.0, interval: float = 0.05, what: str = "condition"):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = predicate()
        if isinstance(value, np.ndarray) or (value is not None and value is not False and value != 0
                                             and value != [] and value != ()):
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def canvas_box(page) -> dict:
    box = page.locator("canvas").first.bounding_box()
    assert box is not None, "no canvas"
    return box


def world_to_screen(client, box: dict, point) -> tuple[float, float]:
    """Where a world point appears in the page: the client's camera (OpenCV frame, vertical fov) and the canvas."""
    from scipy.spatial.transform import Rotation

    w, x, y, z = client.camera.wxyz
    r = Rotation.from_quat([x, y, z, w]).as_matrix()  # camera -> world
    p = r.T @ (np.asarray(point, float) - np.asarray(client.camera.position, float))
    f = (box["height"] / 2.0) / np.tan(client.camera.fov / 2.0)
    return box["x"] + box["width"] / 2.0 + f * p[0] / p[2], box["y"] + box["height"] / 2.0 + f * p[1] / p[2]


def open_tab(page, name: str) -> None:
    page.get_by_role("tab", name=name).click()
    page.wait_for_timeout(200)
