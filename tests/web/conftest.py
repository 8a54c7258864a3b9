"""The browser console against the real server: ``coilpilot serve`` on the twin in a
subprocess (bench.console.ConsoleProcess) and Debian's Chromium driven headless by Playwright.

Every page a test opens records the console's uncaught JavaScript errors; a test that leaves
any fails. Screenshots go to the test's tmp dir and, when ``COILPILOT_ARTIFACTS`` names a
directory, there too; a failed test also leaves a screenshot of each page it had open.
"""

from __future__ import annotations

import logging
import os
import shutil
from collections.abc import Callable, Generator, Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, ViewportSize, expect, sync_playwright
from playwright.sync_api import TimeoutError as PlaywrightTimeoutError

from bench.console import ConsoleProcess

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
ADMIN_PASSWORD = "the console admin's password"
DESKTOP: ViewportSize = {"width": 1280, "height": 800}
TABLET: ViewportSize = {"width": 820, "height": 1180}

expect.set_options(timeout=15_000)
_REPORTS = pytest.StashKey[dict[str, pytest.TestReport]]()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(
    item: pytest.Item, call: pytest.CallInfo[None]
) -> Generator[None, pytest.TestReport, pytest.TestReport]:
    """Keep each phase's report on the item (the page fixture screenshots a failed test)."""
    report: pytest.TestReport = yield
    item.stash.setdefault(_REPORTS, {})[report.when] = report
    return report


SCREENSHOT_TIMEOUT_MS = 15_000
"""A screenshot is an artifact, never a check: on the loaded 2-core CI machine Chromium's
full-page capture sometimes waited 30 s for a frame of the 3D view's frame (its own renderer,
software WebGL) after the console restarted, while every assertion on the page had passed."""


def _screenshot(page: Page, path: Path) -> None:
    """A full-page PNG at ``path`` (and in COILPILOT_ARTIFACTS), or an error logged if
    Chromium cannot capture one in :data:`SCREENSHOT_TIMEOUT_MS`."""
    try:
        page.screenshot(path=path, full_page=True, timeout=SCREENSHOT_TIMEOUT_MS)
    except PlaywrightTimeoutError as exc:
        logging.getLogger(__name__).error("screenshot %s not taken: %s", path.name, exc)
        return
    _save(path)


def _save(path: Path) -> None:
    artifacts = os.environ.get("COILPILOT_ARTIFACTS")
    if artifacts:
        Path(artifacts).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(artifacts) / path.name)


@pytest.fixture(scope="session")
def browser() -> Iterator[Browser]:
    """Chromium, headless. Missing, the browser tests fail (never skip silently): .ci/run
    installs it; elsewhere run `apt-get install chromium`."""
    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} is not installed: apt-get install chromium (.ci/run does)")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True
        )
        yield browser
        browser.close()


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ConsoleProcess]:
    """A running console on the twin with a fresh database (one per test module)."""
    process = ConsoleProcess(tmp_path_factory.mktemp("console"), admin_password=ADMIN_PASSWORD)
    process.start()
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture
def own_console(tmp_path: Path) -> Iterator[ConsoleProcess]:
    """A console of the test's own, not started (for a test that kills and restarts it)."""
    process = ConsoleProcess(tmp_path / "console", admin_password=ADMIN_PASSWORD)
    try:
        yield process
    finally:
        process.stop()


@pytest.fixture(scope="session")
def viewports() -> dict[str, ViewportSize]:
    """The layouts the console must read well at: desktop 1280×800, tablet 820×1180."""
    return {"desktop": DESKTOP, "tablet": TABLET}


Shoot = Callable[[Page, str], Path]


@pytest.fixture
def shoot(tmp_path: Path, request: pytest.FixtureRequest) -> Shoot:
    """``shoot(page, name)``: a full-page PNG of the page, named after the test and step."""
    count = 0

    def take(page: Page, name: str) -> Path:
        nonlocal count
        count += 1
        path = tmp_path / f"{request.node.name}-{count:02d}-{name}.png"
        page.evaluate("window.scrollTo(0, 0)")  # the sticky bar would stand where it was scrolled
        _screenshot(page, path)
        return path

    return take


OpenPage = Callable[..., Page]


@pytest.fixture
def open_page(
    browser: Browser, tmp_path: Path, request: pytest.FixtureRequest
) -> Iterator[OpenPage]:
    """``open_page(url, viewport=DESKTOP)``: a new page in its own context (its own
    sessionStorage); at the end the test fails if a page threw an uncaught error."""
    contexts = []
    pages: list[Page] = []
    errors: list[str] = []

    def make(url: str, viewport: ViewportSize = DESKTOP) -> Page:
        context = browser.new_context(viewport=viewport, accept_downloads=True)
        contexts.append(context)
        page = context.new_page()
        page.on("pageerror", lambda error: errors.append(f"{error}"))
        page.goto(url)
        pages.append(page)
        return page

    yield make
    call = request.node.stash.get(_REPORTS, {}).get("call")
    if call is not None and call.failed:
        for i, page in enumerate(pages):
            _screenshot(page, tmp_path / f"{request.node.name}-failed-{i}.png")
    for context in contexts:
        context.close()
    assert not errors, f"uncaught errors in the page: {errors}"


LogIn = Callable[..., None]


@pytest.fixture
def log_in() -> LogIn:
    """``log_in(page, name="admin", password=...)``: log in on the login page and wait for
    the home page."""

    def enter(page: Page, name: str = "admin", password: str = ADMIN_PASSWORD) -> None:
        page.get_by_label("User name").fill(name)
        page.get_by_label("Password").fill(password)
        page.get_by_role("button", name="Log in").click()
        expect(page.locator("#header")).to_be_visible()
        expect(page.get_by_test_id("health")).to_be_visible()

    return enter
