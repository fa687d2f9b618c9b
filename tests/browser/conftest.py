"""Browser tests: the real viewer, served in-process, driven by Playwright in Debian's headless Chromium.

Never ``playwright install``: the browser is the system's ``/usr/bin/chromium`` (``.ci/run``
installs the Debian package). One demo study, one app and one browser page are shared by the
module's tests (software WebGL compiles its shaders once, ~5 s); each test saves a screenshot
in ``tests/browser/screenshots/`` (git-ignored).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from _browser import free_port, wait_until

CHROMIUM = Path(os.environ.get("FLUOROKIN_CHROMIUM", "/usr/bin/chromium"))
SCREENSHOTS = Path(__file__).resolve().parent / "screenshots"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
    "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
]
VIEWPORT = {"width": 1200, "height": 800}


@pytest.fixture(scope="session")
def chromium_path() -> Path:
    if not CHROMIUM.is_file():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} is missing: .ci/run must install the Debian chromium package")
        pytest.skip(f"{CHROMIUM} not installed (apt-get install -y chromium)")
    pytest.importorskip("playwright")
    return CHROMIUM


@pytest.fixture(scope="session")
def demo_folder(tmp_path_factory) -> Path:
    from sessions.population import PopulationUnavailable

    from viewer.demo_study import build_demo_study

    try:
        return build_demo_study(tmp_path_factory.mktemp("demo"), frames=8, echo=lambda *a: None)
    except PopulationUnavailable as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="session")
def app(demo_folder):
    from viewer.app import FluorokinApp

    viewer = FluorokinApp(demo_folder, port=free_port(), user="browser-test")
    yield viewer
    viewer.stop()


@pytest.fixture(scope="session")
def browser(chromium_path, tmp_path_factory):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(chromium_path),
            args=CHROMIUM_ARGS, headless=True, viewport=VIEWPORT, accept_downloads=True)
        yield context
        context.close()


@pytest.fixture(scope="session")
def page(browser, app):
    """The demo open in one tab, rendered (software WebGL), with its viser client connected."""
    pg = browser.new_page()
    pg.goto(app.url)
    pg.wait_for_selector("canvas", timeout=60_000)
    wait_until(lambda: len(app.server.get_clients()) >= 1, 60, what="the browser's websocket client")
    pg.wait_for_timeout(6000)  # shader compilation in software
    pg.get_by_text(app.study.name).first.wait_for(timeout=30_000)
    yield pg
    pg.close()


@pytest.fixture()
def client(app, page):
    clients = list(app.server.get_clients().values())
    return clients[-1]


@pytest.fixture()
def shot(page, request):
    """``shot()`` saves a screenshot named after the test (and ``shot("suffix")`` more of them)."""
    SCREENSHOTS.mkdir(parents=True, exist_ok=True)
    taken = []

    def take(suffix: str = "") -> Path:
        path = SCREENSHOTS / f"{request.node.name}{'-' + suffix if suffix else ''}.png"
        page.screenshot(path=str(path))
        taken.append(path)
        return path

    yield take
    if not taken:
        take()


