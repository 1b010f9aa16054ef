"""The operator's live page in headless Chromium (Debian's, driven by Playwright) against a real `scanfuse serve`
replaying the shipped recording. A screenshot is left in out/test-artifacts/live-page.png."""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from playwright.sync_api import Browser, ConsoleMessage, Page, sync_playwright
from playwright.sync_api import TimeoutError as PlaywrightTimeout

from tests.utils.server import ALPHA, call, running_server

pytestmark = pytest.mark.timeout(300)
ARTIFACTS = Path(__file__).resolve().parents[2] / "out" / "test-artifacts"
# Debian's chromium has no GPU here: WebGL runs on SwiftShader, which Chromium wants enabled explicitly.
CHROMIUM_ARGS = ["--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--disable-dev-shm-usage"]


def chromium_path() -> str:
    path = os.environ.get("SCANFUSE_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")
    if path is None:
        pytest.fail(
            "no chromium for the browser tests: `make test` installs Debian's with apt-get when root; "
            "otherwise run `sudo apt-get install chromium` (or set SCANFUSE_CHROMIUM to a Chromium binary)"
        )
    return path


@pytest.fixture(scope="module")
def replaying_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """`scanfuse serve` with its default session: the shipped recording replayed in a loop (station alpha)."""
    env = {"SCANFUSE_TOKENS": f"alpha={ALPHA}", "SCANFUSE_DATA_DIR": str(tmp_path_factory.mktemp("data"))}
    with running_server(tmp_path_factory.mktemp("page-server") / "serve.log", env) as base:
        yield base


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as playwright:
        launched = playwright.chromium.launch(executable_path=chromium_path(), args=CHROMIUM_ARGS)
        yield launched
        launched.close()


class ConsoleLog:
    """Console errors and uncaught exceptions of a page."""

    def __init__(self, page: Page) -> None:
        self.errors: list[str] = []
        page.on("console", self._console)
        page.on("pageerror", lambda error: self.errors.append(f"uncaught: {error}"))

    def _console(self, message: ConsoleMessage) -> None:
        if message.type in ("error", "warning") and "GPU stall due to ReadPixels" not in message.text:
            self.errors.append(f"{message.type}: {message.text}")


@pytest.fixture(scope="module")
def live(browser: Browser, replaying_server: str) -> Iterator[tuple[Page, ConsoleLog]]:
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    log = ConsoleLog(page)
    page.goto(f"{replaying_server}/?token={ALPHA}")
    yield page, log
    page.close()


def counter(page: Page, name: str) -> float:
    """A counter's value; for a live estimate shown as "value ± standard error", the value (the error is checked
    to be a number in [0, 1))."""
    text = page.inner_text(f"#count-{name}").replace(",", "").replace("\N{EN DASH}", "nan")
    value, _, error = text.partition(" \N{PLUS-MINUS SIGN} ")
    if error:
        assert 0 <= float(error) < 1, text
    return float(value)


def wait_for(page: Page, expression: str, timeout_s: float = 120) -> Any:
    """Wait until ``expression`` holds in the page; on a timeout, fail with what the page's state was."""
    try:
        return page.wait_for_function(expression, timeout=timeout_s * 1000).json_value()
    except PlaywrightTimeout:
        seen = page.evaluate(
            "() => window.scanfuse && JSON.stringify({debug: window.scanfuse.debug, session: window.scanfuse.state"
            ".sessionId, state: window.scanfuse.state.sessionState, counters: window.scanfuse.state.counters, "
            "banner: document.getElementById('banner').textContent})"
        )
        pytest.fail(f"timed out after {timeout_s} s waiting for {expression}; the page: {seen}")


def test_the_page_loads_and_the_point_count_shown_rises(live: tuple[Page, ConsoleLog]) -> None:
    page, log = live
    assert page.title() == "scanfuse: live scan"
    wait_for(page, "() => Number(document.getElementById('count-points').textContent.replace(/,/g, '')) > 0")
    first = counter(page, "points")
    wait_for(page, f"() => Number(document.getElementById('count-points').textContent.replace(/,/g, '')) > {first}")
    assert counter(page, "points") > first and counter(page, "frames") >= 1
    wait_for(page, "() => window.scanfuse.debug.cloudPointsDrawn > 1000")
    assert 0 < counter(page, "confidence") <= 1
    assert page.inner_text("#session-state") == "running"
    assert log.errors == []


def test_updates_are_coalesced_and_a_screenshot_is_saved(live: tuple[Page, ConsoleLog]) -> None:
    page, log = live
    wait_for(page, "() => window.scanfuse.debug.sliceRenders > 0 && window.scanfuse.state.regions.size > 0")
    start = page.evaluate("() => ({...window.scanfuse.debug, t: performance.now()})")
    page.wait_for_timeout(4000)
    # at least 4 s with a frame message in them: a refresh of the statistics (seconds at 1 cm on a slow machine)
    # pauses the replay's frames, not the coalescing measured here
    wait_for(page, f"() => window.scanfuse.debug.frameMessages > {start['frameMessages']}", timeout_s=60)
    end = page.evaluate("() => ({...window.scanfuse.debug, t: performance.now()})")
    seconds = (end["t"] - start["t"]) / 1000
    frames = end["frameMessages"] - start["frameMessages"]
    fetches = end["cloudFetches"] - start["cloudFetches"]
    assert frames > 0, "the replay should keep sending frame messages"
    assert fetches <= seconds / 0.7 + 1  # the cloud is re-fetched at most every 700 ms, whatever the frame rate
    # one ack per delivered update (+1: the ack of a message that came just before the start)
    assert end["acks"] - start["acks"] <= end["messages"] - start["messages"] + 1
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "live-page.png"
    page.screenshot(path=str(shot))
    assert shot.stat().st_size > 20_000
    drawn = page.evaluate("() => window.scanfuse.litFraction()")
    assert drawn > 0.02  # the cloud is on the canvas, not a blank background
    assert log.errors == []


def test_regions_are_listed_by_rank_and_a_click_moves_the_camera_to_the_next_view(
    live: tuple[Page, ConsoleLog],
) -> None:
    page, log = live
    # the state and the list are read in one evaluation, once the list shows the state: the live replay relabels
    # regions as frames come, and the list is redrawn on the next animation frame
    regions, texts = wait_for(
        page,
        """() => {
            const texts = [...document.querySelectorAll('#region-list li')].map((li) => li.innerText);
            if (window.scanfuse.state.regionsDirty || texts.length === 0) return null;
            return [window.scanfuse.regionIds().map((id) => window.scanfuse.state.regions.get(id)), texts];
        }""",
    )
    gains = [r["gain"] for r in regions]
    assert gains == sorted(gains, reverse=True) and len(regions) <= 50
    assert len(texts) == len(regions) and counter(page, "regions") >= len(regions)
    assert regions[0]["kind"] in texts[0] and "cm²" in texts[0]

    before = page.evaluate("() => window.scanfuse.camera()")
    target_id = regions[min(1, len(regions) - 1)]["id"]
    page.locator(f"#region-list li[data-region-id='{target_id}']").click()
    wait_for(page, f"() => window.scanfuse.state.lastSelection?.id === {target_id}")
    wait_for(page, "() => !window.scanfuse.camera().moving")  # it moves there over 600 ms
    after = page.evaluate("() => window.scanfuse.camera()")
    chosen = page.evaluate("() => window.scanfuse.state.lastSelection")
    assert np.linalg.norm(np.subtract(after["position"], before["position"])) > 1e-3
    np.testing.assert_allclose(after["position"], chosen["position"], atol=1e-3)
    np.testing.assert_allclose(after["target"], chosen["target"], atol=1e-3)
    # the view chosen is the region's suggested one (regions are refined as frames come: allow for that)
    region = page.evaluate(f"() => window.scanfuse.state.regions.get({target_id})")
    if region is not None:
        assert np.linalg.norm(np.subtract(chosen["target"], region["next_view"]["target"])) < 0.25
    assert page.locator("#region-list li.selected").get_attribute("data-region-id") == str(target_id)
    assert log.errors == []


def test_next_views_are_drawn_as_frusta_and_a_click_on_one_flies_there(live: tuple[Page, ConsoleLog]) -> None:
    page, log = live
    views = wait_for(
        page,
        """() => {
            const s = window.scanfuse;
            return s.state.nextViews.length > 0 && s.debug.frustaDrawn === s.state.nextViews.length
                ? s.state.nextViews : null;
        }""",
    )
    assert 1 <= len(views) <= 3
    gains = [v["gain"] for v in views]
    assert gains == sorted(gains, reverse=True)
    # look at the first view's camera from behind it, along its own axis: its ball is then in the middle of the
    # view; the replay goes on and the views with it, so aim and click again if they changed in between
    for _ in range(5):
        first = page.evaluate("() => window.scanfuse.state.nextViews[0]")
        pose = np.array(first["pose"]).reshape(4, 4)
        behind = pose[:3, 3] - 0.5 * pose[:3, 2]
        page.evaluate(f"() => window.scanfuse.lookFrom({behind.tolist()}, {first['target']})")
        spot = page.evaluate("() => window.scanfuse.viewOnScreen(0)")
        assert spot is not None and -1 < spot["z"] < 1
        page.mouse.click(spot["x"], spot["y"])
        if page.evaluate("() => window.scanfuse.state.lastViewSelection?.index === 0"):
            break
    chosen = page.evaluate("() => window.scanfuse.state.lastViewSelection")
    assert chosen is not None and chosen["index"] == 0
    wait_for(page, "() => !window.scanfuse.camera().moving")
    after = page.evaluate("() => window.scanfuse.camera()")
    np.testing.assert_allclose(after["position"], chosen["position"], atol=1e-3)
    np.testing.assert_allclose(after["target"], chosen["target"], atol=1e-3)
    assert np.linalg.norm(np.subtract(chosen["position"], first["position"])) < 0.5  # the view clicked, or its update
    assert log.errors == []


def test_a_slice_image_renders_and_follows_the_controls(live: tuple[Page, ConsoleLog]) -> None:
    page, log = live
    wait_for(page, "() => window.scanfuse.debug.sliceRenders > 0")
    assert page.evaluate("() => document.getElementById('slice-image').width") == 128
    colours = page.evaluate(
        """() => { const c = document.getElementById('slice-image');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; const seen = new Set();
        for (let i = 0; i < d.length; i += 4) seen.add((d[i] << 16) | (d[i + 1] << 8) | d[i + 2]);
        return seen.size; }"""
    )
    assert colours > 10  # a map, not a flat image
    renders = page.evaluate("() => window.scanfuse.debug.sliceRenders")
    page.select_option("#slice-kind", "uncertainty")
    page.locator("#slice-elevation").fill("60")
    wait_for(page, "() => document.getElementById('slice-info').textContent.startsWith('uncertainty')")
    wait_for(page, f"() => window.scanfuse.debug.sliceRenders > {renders}")
    # while the session runs the maps read the cells of the last refresh: a tilted slice can miss them at first
    wait_for(page, "() => window.scanfuse.debug.lastSliceMax > 0")
    assert log.errors == []


def test_start_and_stop_a_capture_from_the_page(live: tuple[Page, ConsoleLog], replaying_server: str) -> None:
    page, log = live
    page.select_option("#source-picker", label="synthetic sphere")
    before = {s["id"] for s in call("GET", f"{replaying_server}/sessions", token=ALPHA)[1]}
    shown = page.evaluate("() => window.scanfuse.state.sessionId")
    page.click("#start-capture")
    wait_for(page, f"() => window.scanfuse.state.sessionId !== '{shown}'")
    created = {s["id"] for s in call("GET", f"{replaying_server}/sessions", token=ALPHA)[1]} - before
    assert len(created) == 1
    (session_id,) = created
    wait_for(page, f"() => window.scanfuse.state.sessionId === '{session_id}'")
    wait_for(page, "() => window.scanfuse.debug.cloudPointsDrawn > 100 && window.scanfuse.state.counters.frames > 0")
    assert page.url.split("?")[0].endswith(f"/view/{session_id}")
    wait_for(page, f"() => document.getElementById('session-picker').value === '{session_id}'")
    # the synthetic source may end on its own meanwhile (the button is then disabled): check and click in one step
    page.evaluate("() => { const b = document.getElementById('stop-capture'); if (!b.disabled) b.click(); }")
    wait_for(page, "() => ['stopped', 'stopping'].includes(document.getElementById('session-state').textContent)")
    status = call("GET", f"{replaying_server}/sessions/{session_id}", token=ALPHA)[1]
    assert status["state"] in ("stopped", "stopping")
    assert log.errors == []


def test_a_page_opened_on_a_session_shows_it_and_asks_for_a_token(browser: Browser, replaying_server: str) -> None:
    sessions = call("GET", f"{replaying_server}/sessions", token=ALPHA)[1]
    default = next(s for s in sessions if s["source"]["kind"] == "recording")
    page = browser.new_page()
    try:
        page.goto(f"{replaying_server}/view/{default['id']}")  # no token: the page asks for one
        page.wait_for_selector("#token-box:not([hidden])")
        page.fill("#token-input", ALPHA)
        page.click("#token-form button")
        wait_for(page, f"() => window.scanfuse.state.sessionId === '{default['id']}'")
        wait_for(page, "() => window.scanfuse.state.counters.points > 0")
        wait_for(page, f"() => document.getElementById('session-picker').value === '{default['id']}'")
        page.goto(f"{replaying_server}/view/no-such-session?token={ALPHA}")
        wait_for(page, "() => document.getElementById('banner').textContent.includes('no-such-session')")
    finally:
        page.close()


def test_a_camera_without_poses_shows_its_tracking_state_and_when_it_is_lost(
    browser: Browser, replaying_server: str
) -> None:
    from ingest import open_source
    from ingest.sample_data import DEFAULT_RECORDING, sample_path
    from tests.utils.server import frame_query, png16

    created = call("POST", f"{replaying_server}/sessions", token=ALPHA, body={"source": {"kind": "push"}})[1]
    session = created["id"]
    frames = [f for f in open_source("recording", path=sample_path(DEFAULT_RECORDING)) if f.seq in (0, 1, 2, 400)]

    def push(frame: Any) -> None:
        query = "&".join(p for p in frame_query(frame).split("&") if not p.startswith("pose="))
        answer = call(
            "POST",
            f"{replaying_server}/sessions/{session}/frames?{query}",
            token=ALPHA,
            body=png16(frame.depth),
            content_type="image/png",
        )
        assert answer[0] == 202, answer

    page = browser.new_page()
    try:
        for frame in frames[:3]:
            push(frame)
        page.goto(f"{replaying_server}/view/{session}?token={ALPHA}")
        wait_for(page, "() => document.getElementById('count-tracking').textContent === 'tracking'")
        push(frames[3])  # seq 400 looks where frames 0-2 barely saw: lost
        wait_for(page, "() => document.getElementById('count-tracking').textContent === 'lost'")
        assert page.get_attribute("#count-tracking", "class") == "tracking lost"
        assert counter(page, "rejected") == 1
    finally:
        page.close()
        call("DELETE", f"{replaying_server}/sessions/{session}", token=ALPHA)


def test_without_webgl_counters_regions_and_the_slice_still_update(browser: Browser, replaying_server: str) -> None:
    # a real Chromium with WebGL switched off (as with a blocked driver or a locked-down kiosk browser)
    plain = browser.browser_type.launch(
        executable_path=chromium_path(), args=["--disable-3d-apis", "--disable-dev-shm-usage"]
    )
    try:
        page = plain.new_page(viewport={"width": 1400, "height": 1000})
        log = ConsoleLog(page)
        page.goto(f"{replaying_server}/?token={ALPHA}")
        page.wait_for_selector("#no-webgl")
        assert "needs WebGL" in page.inner_text("#no-webgl")
        assert page.evaluate("() => window.scanfuse.webgl") is False
        wait_for(page, "() => window.scanfuse.state.counters.points > 0")
        first = counter(page, "points")
        wait_for(page, f"() => Number(document.getElementById('count-points').textContent.replace(/,/g, '')) > {first}")
        wait_for(page, "() => document.querySelectorAll('#region-list li').length > 0")
        wait_for(page, "() => window.scanfuse.debug.sliceRenders > 0 && window.scanfuse.debug.lastSliceMax > 0")
        assert page.evaluate("() => window.scanfuse.selectRegion(window.scanfuse.regionIds()[0])") is True
        # three.js reports the failed context (why, then that it failed); nothing else goes wrong
        assert [e for e in log.errors if not e.startswith("error: THREE.WebGLRenderer:")] == [], log.errors
        assert 1 <= len(log.errors) <= 3, log.errors
    finally:
        plain.close()


def test_the_token_stays_out_of_every_address_and_the_page_still_works(browser: Browser, replaying_server: str) -> None:
    page = browser.new_page()
    addresses: list[str] = []
    page.on("request", lambda request: addresses.append(request.url))
    page.on("websocket", lambda socket: addresses.append(socket.url))
    try:
        page.goto(f"{replaying_server}/?token={ALPHA}")  # a bookmarked address with the token, for compatibility
        wait_for(page, "() => window.scanfuse.state.counters.points > 0")
        wait_for(page, "() => window.scanfuse.debug.frameMessages > 0")  # the WebSocket's frame messages
        assert ALPHA not in page.url and "token" not in page.url, page.url  # stripped from the address bar
        assert page.evaluate("() => sessionStorage.getItem('scanfuse-token')") == ALPHA
        assert page.evaluate("() => localStorage.getItem('scanfuse-token')") is None
        wait_for(page, "() => window.scanfuse.state.sessionId !== null")
        assert any(a.startswith("ws") for a in addresses), addresses
        assert [a for a in addresses[1:] if ALPHA in a or "token=" in a] == [], addresses  # but the first: goto's
        page.reload()  # the same tab keeps its token: the page works without asking again
        wait_for(page, "() => window.scanfuse.state.counters.points > 0 && window.scanfuse.debug.frameMessages > 0")
        assert page.evaluate("() => document.getElementById('token-box').hidden") is True
        assert [a for a in addresses[1:] if ALPHA in a or "token=" in a] == [], addresses
    finally:
        page.close()
