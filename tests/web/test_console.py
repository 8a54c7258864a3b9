"""The browser console in a real browser against the real server on the twin: a treatment
session end to end (subject, robot-driven calibration, registration, F3, preview, confirm,
contact, STOP from the keyboard, abort, review, replay, CSV export), the login failure, a 422
shown field by field, the admin page, and the banner while the live stream is down across a
server restart. Each step is screenshotted (tests/web/conftest.py)."""

from __future__ import annotations

import csv
import io
import re
import time
from collections.abc import Callable
from pathlib import Path

from playwright.sync_api import Page, ViewportSize, expect

from bench.console import ConsoleProcess

OpenPage = Callable[..., Page]
Shoot = Callable[[Page, str], Path]
LogIn = Callable[..., None]
Viewports = dict[str, ViewportSize]

CALIBRATION_TIMEOUT_MS = 150_000
CONTACT_TIMEOUT_MS = 90_000
LANDMARKS = ("nasion", "lpa", "rpa", "forehead", "inion", "vertex")
SCALP_POINTS = 4


def _step_done(page: Page, key: str) -> None:
    expect(page.locator(f'.steps li[data-step="{key}"]')).to_have_class(re.compile(r"\bdone\b"))


def _next(page: Page, key: str) -> None:
    page.get_by_test_id("next-step").click()
    expect(page.locator(f'.steps li[data-step="{key}"]')).to_have_class(re.compile(r"\bcurrent\b"))


def _wait_for_contact(page: Page, resumes: int = 2) -> None:
    """Wait for ``in_contact``. An approach held because the console went silent (its
    heartbeat over 1 s old on the server: seen in CI, with Chromium, the console, the worker
    and the test sharing 2 cores) is resumed as an operator would, after the page has said
    why, up to ``resumes`` times; any other end fails."""
    state = page.get_by_test_id("session-state")
    deadline = time.monotonic() + CONTACT_TIMEOUT_MS / 1000
    while True:
        expect(state).to_have_text(
            re.compile(r"^(in_contact|hold|retracting|fault|done)$"),
            timeout=max(1, round((deadline - time.monotonic()) * 1000)),
        )
        seen = state.inner_text()
        if seen == "in_contact":
            return
        assert seen == "hold" and resumes > 0, f"the approach ended in {seen}, not in contact"
        expect(page.get_by_test_id("held-because")).to_contain_text("went silent")
        resume = page.locator('[data-command="Resume"]')
        expect(resume).to_be_enabled()
        resume.click()
        expect(state).not_to_have_text("hold")
        resumes -= 1


def _scrub(page: Page, fraction: float) -> None:
    page.get_by_test_id("scrubber").evaluate(
        """(el, f) => {
            const lo = Number(el.min), hi = Number(el.max);
            el.value = String(lo + f * (hi - lo));
            el.dispatchEvent(new Event("input", { bubbles: true }));
        }""",
        fraction,
    )


def test_a_wrong_password_is_refused_with_the_servers_message(
    console: ConsoleProcess, open_page: OpenPage, shoot: Shoot
) -> None:
    page = open_page(console.url)
    page.get_by_label("User name").fill("admin")
    page.get_by_label("Password").fill("not the password")
    page.get_by_role("button", name="Log in").click()
    error = page.get_by_test_id("login-form").locator(".error")
    expect(error).to_contain_text("Log in failed (HTTP 401): wrong user name or password")
    expect(page.locator("#header")).to_be_hidden()
    shoot(page, "login-refused")


def test_a_422_from_the_api_is_shown_field_by_field_next_to_the_form(
    console: ConsoleProcess, open_page: OpenPage, shoot: Shoot, log_in: LogIn
) -> None:
    page = open_page(console.url)
    log_in(page)
    page.locator('#nav a[data-page="session"]').click()
    form = page.get_by_test_id("new-subject")
    form.get_by_test_id("subject-code").fill("no spaces allowed")
    form.get_by_test_id("subject-circumference_m").fill("150")  # cm: 1.5 m is no head
    form.get_by_test_id("create-subject").click()
    error = form.locator(".error")
    expect(error).to_contain_text("Create subject failed (HTTP 422): invalid request")
    expect(error.locator('li[data-field="body.code"]')).to_contain_text("Code")
    expect(error.locator('li[data-field="body.code"]')).to_contain_text("pattern")
    expect(error.locator('li[data-field="body.head_measurements"]')).to_contain_text(
        "circumference_m must be in [0.05, 1] m"
    )
    shoot(page, "subject-422")


def test_space_types_in_a_text_field_but_escape_there_stops_the_robot(
    console: ConsoleProcess, open_page: OpenPage, log_in: LogIn
) -> None:
    page = open_page(console.url)
    log_in(page)
    page.locator('#nav a[data-page="session"]').click()
    code = page.get_by_test_id("subject-code")
    code.click()
    page.keyboard.type("A B")
    expect(code).to_have_value("A B")
    expect(page.get_by_test_id("stop-reply")).not_to_contain_text("STOP")
    page.keyboard.press("Escape")
    expect(page.get_by_test_id("stop-reply")).to_contain_text("STOP (Escape) sent")
    page.get_by_test_id("safety-state").click()  # focus off the field: Space is STOP again
    page.keyboard.press("Space")
    expect(page.get_by_test_id("stop-reply")).to_contain_text("STOP (Space) sent")


def test_admin_users_tokens_shown_once_audit_verified_and_a_revoked_login_returns_to_login(
    console: ConsoleProcess, open_page: OpenPage, shoot: Shoot, log_in: LogIn
) -> None:
    page = open_page(console.url)
    log_in(page)
    page.get_by_test_id("take-lock").click()  # home page: logged as control.lock
    expect(page.get_by_test_id("lock-holder")).to_contain_text("held by admin (you)")
    page.get_by_role("button", name="Release control").click()
    expect(page.get_by_test_id("lock-holder")).to_contain_text("free")
    page.locator('#nav a[data-page="admin"]').click()
    page.get_by_test_id("user-name").fill("ris")
    page.get_by_test_id("user-role").select_option("integration")
    page.get_by_test_id("user-password").fill("short")
    page.get_by_test_id("create-user").click()
    expect(page.locator(".error").first).to_contain_text("at least 12 characters")
    page.get_by_test_id("user-password").fill("a long integration password")
    page.get_by_test_id("create-user").click()
    expect(page.get_by_test_id("users")).to_contain_text("integration")
    page.get_by_test_id("token-user").select_option(label="ris (integration)")
    page.get_by_test_id("token-name").fill("hospital-ris")
    page.get_by_test_id("create-token").click()
    secret = page.get_by_test_id("token-secret")
    expect(secret).to_contain_text("shown once")
    expect(secret.locator("code")).to_have_text(re.compile(r"^cp_\S{20,}$"))
    expect(page.get_by_test_id("tokens")).to_contain_text("hospital-ris")
    expect(page.get_by_test_id("audit-verify")).to_contain_text(
        re.compile(r"chain verified: \d+ entries, head [0-9a-f]{16}")
    )
    expect(page.get_by_test_id("audit")).to_contain_text("control.unlock")
    shoot(page, "admin")
    # revoking this page's own login token: its next request is a 401 -> the login page
    prefix = page.evaluate("sessionStorage.getItem('coilpilot.token')")[:8]
    own = page.get_by_test_id("tokens").get_by_role("row").filter(has_text=prefix)
    own.get_by_role("button", name="Revoke").click()
    expect(page.get_by_test_id("login-form")).to_contain_text("You were logged out")
    assert page.evaluate("sessionStorage.getItem('coilpilot.token')") is None
    shoot(page, "logged-out-on-401")


def test_a_session_from_subject_to_contact_stop_review_and_csv_export(
    console: ConsoleProcess, open_page: OpenPage, shoot: Shoot, log_in: LogIn, viewports: Viewports
) -> None:
    page = open_page(console.url)
    shoot(page, "login")
    log_in(page)
    shoot(page, "home")

    # subject, with the tape measures in cm
    page.locator('#nav a[data-page="session"]').click()
    page.get_by_test_id("subject-code").fill("E2E-1")
    for key, cm in (("nasion_inion_m", "36"), ("tragus_tragus_m", "35"), ("circumference_m", "57")):
        page.get_by_test_id(f"subject-{key}").fill(cm)
    page.get_by_test_id("create-subject").click()
    _step_done(page, "subject")
    expect(page.locator('.steps li[data-step="subject"]')).to_contain_text("E2E-1")
    shoot(page, "subject")

    # robot-driven calibration (the shell the twin reaches from its start pose)
    _next(page, "calibration")
    page.get_by_test_id("take-lock").click()
    expect(page.get_by_test_id("lock-holder")).to_contain_text("held by admin (you)")
    page.get_by_test_id("no-subject").check()
    page.get_by_test_id("multi-pose").locator("summary").click()
    for key, value in (("poses", "8"), ("distance", "200"), ("speed", "100"), ("seed", "1")):
        page.get_by_test_id(f"cal-{key}").fill(value)
    page.get_by_test_id("start-calibration").click()
    expect(page.get_by_test_id("calibration-progress")).to_contain_text("of 8")
    shoot(page, "calibration-running")
    accept = page.get_by_test_id("accept-calibration")
    expect(accept).to_be_visible(timeout=CALIBRATION_TIMEOUT_MS)
    residuals = page.get_by_test_id("calibration-residuals")
    expect(residuals).to_contain_text("within the acceptance bounds")
    expect(residuals.locator("tbody tr")).to_have_count(8)
    shoot(page, "calibration-residuals")
    accept.click()
    _step_done(page, "calibration")

    # registration: every landmark and a few scalp points with the stylus
    _next(page, "registration")
    for name in LANDMARKS:
        page.get_by_test_id(f"digitize-{name}").click()
        expect(page.get_by_test_id(f"digitize-{name}")).to_have_text(f"Again: {name}")
    for count in range(1, SCALP_POINTS + 1):
        page.get_by_test_id("digitize-scalp").click()
        expect(page.get_by_test_id("digitized")).to_contain_text(f"{count} scalp points")
    expect(page.get_by_test_id("digitized")).to_contain_text("mm")
    page.get_by_test_id("compute-registration").click()
    expect(page.get_by_test_id("registration-verdict")).to_contain_text("good")
    expect(page.get_by_test_id("fre")).to_have_text(re.compile(r"^\d+\.\d\d mm$"))
    shoot(page, "registration")
    _step_done(page, "registration")

    # target: F3 (the default position)
    _next(page, "target")
    expect(page.get_by_test_id("position")).to_have_value("F3")  # the server's default
    expect(page.get_by_test_id("position").locator("option")).to_have_count(21)
    expect(page.get_by_test_id("position-what")).to_contain_text(
        "F3: frontal, left (the usual scalp mark of the left dorsolateral prefrontal cortex)"
    )
    page.get_by_test_id("make-1020").click()
    expect(page.get_by_test_id("target-current")).to_contain_text("F3 (10-20)")
    # a manual nudge 2 mm anterior, saved as its own target; then back to F3 for the session
    page.get_by_test_id("nudge-pad").focus()
    page.keyboard.press("ArrowUp")
    page.keyboard.press("ArrowUp")
    expect(page.get_by_test_id("nudge-pad")).to_contain_text("now 2 mm anterior")
    page.get_by_test_id("save-nudge").click()
    expect(page.get_by_test_id("target-current")).to_contain_text("F3 2 mm anterior (manual)")
    shoot(page, "target")
    f3_row = page.get_by_test_id("target-list").get_by_role("row", name=re.compile(r"^1 F3 10-20"))
    f3_row.get_by_role("button").click()
    expect(page.get_by_test_id("target-current")).to_contain_text("Target 1: F3 (10-20)")
    _step_done(page, "target")

    # plan preview, then the explicit confirmation of that plan
    _next(page, "plan")
    page.get_by_test_id("plan").click()
    expect(page.get_by_test_id("plan-preview")).to_be_visible()
    plan_id = page.get_by_test_id("plan-id").inner_text().removeprefix("plan ")
    expect(page.get_by_test_id("plan-duration")).to_have_text(re.compile(r"^\d+\.\d s$"))
    # phase 2 runs on the keep-out sphere's surface: the words say so, not a bare "0.0 mm"
    expect(page.get_by_test_id("plan-clearance")).to_have_text("0 mm: on its surface, by design")
    expect(page.get_by_test_id("plan-phases")).to_contain_text("phase 3 goes in along the line")
    shoot(page, "plan-preview")
    _next(page, "confirm")
    confirm = page.get_by_test_id("confirm")
    expect(confirm).to_have_text(f"Confirm approach: plan {plan_id}")
    expect(confirm).to_be_enabled()
    shoot(page, "confirm")
    confirm.click()

    # live: contact, then the plotted values change
    expect(page.locator('.steps li[data-step="live"]')).to_have_class(re.compile(r"\bcurrent\b"))
    _wait_for_contact(page)
    indicator = page.locator('#safetybar .indicator[data-flag="IN_CONTACT"]')
    expect(indicator).to_have_attribute("data-on", "true")
    force = page.locator('[data-live="force_meas_n"]')
    expect(force).to_have_text(re.compile(r"^F_c \d+\.\d N$"))
    first = force.inner_text()
    expect(force).not_to_have_text(first)
    expect(page.locator('[data-live="e_m"]')).to_have_text(re.compile(r"^e \d+\.\d\d mm$"))
    shoot(page, "in-contact")
    page.set_viewport_size(viewports["tablet"])
    shoot(page, "in-contact-tablet")
    page.set_viewport_size(viewports["desktop"])

    # STOP from the keyboard: the robot stops where it is, the session is in fault
    page.keyboard.press("Space")
    expect(page.get_by_test_id("stop-reply")).to_contain_text("STOP (Space) sent")
    expect(page.get_by_test_id("safety-state")).to_contain_text("fault")
    expect(page.get_by_test_id("session-state")).to_have_text("fault")
    shoot(page, "stopped")
    page.get_by_test_id("abort").click()
    expect(page.get_by_test_id("session-outcome")).to_contain_text("aborted")
    shoot(page, "aborted")

    # review: the session in the list, its plots, the replay and the CSV export
    page.get_by_test_id("open-review").click()
    expect(page.get_by_test_id("overview").locator("canvas")).to_have_count(4)
    expect(page.get_by_test_id("report")).to_contain_text("aborted")
    expect(page.get_by_test_id("events")).to_contain_text("session.confirmed")
    numbers = page.get_by_test_id("replay-numbers")
    _scrub(page, 0.0)
    expect(numbers.locator('[data-replay="state"]')).to_contain_text("approaching")
    start_coil = numbers.locator('[data-replay="coil"]').inner_text()
    _scrub(page, 0.999)
    expect(numbers.locator('[data-replay="state"]')).to_contain_text("fault")
    expect(numbers.locator('[data-replay="coil"]')).not_to_have_text(start_coil)
    expect(page.get_by_test_id("replay-time")).to_contain_text("into the recording")
    shoot(page, "review")
    page.set_viewport_size(viewports["tablet"])
    shoot(page, "review-tablet")
    page.set_viewport_size(viewports["desktop"])

    with page.expect_download() as download:  # a one-time link: the browser downloads it
        page.get_by_test_id("export-csv").click()
    assert "/export/download?ticket=" in download.value.url
    assert download.value.suggested_filename.endswith(".csv")
    saved = Path(download.value.path())
    rows = list(csv.DictReader(io.StringIO(saved.read_text())))
    assert rows, "the CSV has no rows"
    assert {"seq", "t_s", "session_state", "e_m", "force_meas_n"} <= set(rows[0])
    times = [float(row["t_s"]) for row in rows]
    assert times == sorted(times)
    states = {row["session_state"] for row in rows}
    assert {"approaching", "in_contact", "fault"} <= states, states

    page.locator('#nav a[data-page="review"]').click()
    page.get_by_test_id("filter-outcome").select_option("aborted")
    expect(page.get_by_test_id("session-list")).to_contain_text("E2E-1")
    page.get_by_test_id("filter-outcome").select_option("completed")
    expect(page.get_by_test_id("session-list")).to_contain_text("No sessions match")
    shoot(page, "review-list")


def test_the_banner_says_since_when_the_live_stream_is_down_and_clears_after_a_restart(
    own_console: ConsoleProcess, open_page: OpenPage, shoot: Shoot, log_in: LogIn
) -> None:
    own_console.start()
    page = open_page(own_console.url)
    log_in(page)
    banner = page.get_by_test_id("disconnected-banner")
    tracking = page.locator('#safetybar .indicator[data-flag="TRACKING_FRESH"]')
    expect(tracking).to_have_attribute("data-on", "true")
    expect(banner).to_be_hidden()
    own_console.kill()
    expect(banner).to_contain_text(re.compile(r"disconnected since \d\d:\d\d:\d\d"))
    expect(page.locator("main .error").first).to_contain_text("no answer from the console")
    shoot(page, "disconnected")
    own_console.start()
    expect(banner).to_be_hidden(timeout=30_000)
    expect(page.get_by_test_id("health")).to_contain_text("alive")
    shoot(page, "reconnected")


BUSY_MS = 8000
"""How long the test blocks one rendered frame of the 3D view [ms]: far longer than STOP
needs (a generous deadline, not a timing assertion)."""

_RECORD_STOP_REPLIES = """() => {
    window.__stopSent = {};
    const reply = document.querySelector('[data-testid="stop-reply"]');
    new MutationObserver(() => {
        const how = /STOP \\((\\w+)\\) sent/.exec(reply.textContent);
        if (how && !(how[1] in __stopSent)) __stopSent[how[1]] = Date.now();
    }).observe(reply, { childList: true, subtree: true, characterData: true });
}"""
"""Notes in the page when each STOP's answer arrives (the test cannot look while the view is
blocked: Playwright's own calls into the page wait for every frame)."""


def _wait_for_log(console: ConsoleProcess, line: re.Pattern[str], timeout_s: float = 30.0) -> None:
    """Wait until the console's log has a line matching ``line`` (the deadline is generous)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if line.search(console.log_file.read_text(errors="replace")):
            return
        time.sleep(0.1)
    raise AssertionError(f"no log line like {line.pattern!r}:\n{console.log_tail()}")


def test_stop_reaches_the_server_while_the_3d_view_is_blocked_rendering_a_frame(
    console: ConsoleProcess, open_page: OpenPage, shoot: Shoot, log_in: LogIn
) -> None:
    page = open_page(console.url)
    log_in(page)
    page.locator('#nav a[data-page="session"]').click()
    # this Chromium renders WebGL in software: the view starts off and says why
    expect(page.get_by_test_id("view3d-off")).to_contain_text("renders 3D on the CPU")
    page.get_by_test_id("view3d-show").click()
    iframe = page.get_by_test_id("view3d")
    expect(iframe).to_have_attribute("sandbox", "allow-scripts")
    expect(iframe).to_have_attribute("src", re.compile(r"^/view/k/[A-Za-z0-9_-]{40,}/$"))
    handle = iframe.element_handle()
    assert handle is not None
    view = handle.content_frame()
    assert view is not None
    view.wait_for_selector("canvas", timeout=60_000)  # viser's scene is up
    _wait_for_log(console, re.compile(r'"WebSocket /view/k/\[redacted\]\S*" \[accepted\]'))
    # Chromium renders the sandboxed view in a process of its own: an out-of-process iframe
    cdp = page.context.new_cdp_session(page)
    targets = cdp.send("Target.getTargets")["targetInfos"]
    assert any(t["type"] == "iframe" and "/view/k/" in t["url"] for t in targets), targets
    shoot(page, "view3d")

    iframe.click()  # turning the scene gives the view the focus; the console takes it back
    stop_box = page.get_by_test_id("stop").bounding_box()
    assert stop_box is not None
    page.evaluate(_RECORD_STOP_REPLIES)
    # one frame of the view takes BUSY_MS to render: its process's main thread is blocked
    view.evaluate(
        """(ms) => requestAnimationFrame(() => {
            window.__busyFrom = Date.now();
            const end = performance.now() + ms;
            while (performance.now() < end) {}
            window.__busyTo = Date.now();
        })""",
        BUSY_MS,
    )
    # the view's next frame has begun (checked below); on the loaded CI machine it began up
    # to 0.8 s after the request, so the wait is 1.5 s, well inside the busy frame
    page.wait_for_timeout(1500)
    page.keyboard.press("Space")
    page.wait_for_timeout(1000)
    page.mouse.click(stop_box["x"] + stop_box["width"] / 2, stop_box["y"] + stop_box["height"] / 2)
    expect(page.get_by_test_id("stop-reply")).to_contain_text("STOP (button) sent")
    sent = page.evaluate("window.__stopSent")
    busy_from, busy_to = view.evaluate("[window.__busyFrom, window.__busyTo]")
    # both answers came from the server while the view's frame was still rendering
    assert busy_from <= sent["Space"] < sent["button"] < busy_to, (busy_from, sent, busy_to)
