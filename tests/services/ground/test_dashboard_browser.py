"""The dashboard in a real headless Chromium (Debian's package, driven by Playwright): it must
show the published phase, services, map and preview, and put an operator's Abort on the bus;
an observer gets no buttons. Skips (with the reason) only when chromium or playwright is missing;
$LARS_CHROMIUM names another chromium binary."""

from __future__ import annotations

import os
import shutil
import time
from pathlib import Path

import pytest
from ground_fake import PHASE, SERVICES, TARGET, decode_commands, wait_for

REPO = Path(__file__).resolve().parents[3]
CHROMIUM = os.environ.get("LARS_CHROMIUM") or shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
MAP_BG = (16, 20, 26)  # app.js MAP_BG #10141a


@pytest.fixture
def page(tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright not installed (pip install playwright)")
    if not Path(CHROMIUM).is_file():
        pytest.skip(f"no chromium at {CHROMIUM} (apt-get install -y chromium)")
    errors: list[str] = []
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(tmp_path / "chromium-profile"), executable_path=CHROMIUM,
                                                   headless=True, args=ARGS, viewport={"width": 1400, "height": 1100})
        try:
            pg = ctx.new_page()
            pg.on("pageerror", lambda e: errors.append(f"page error: {e}"))
            pg.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type == "error" else None)
            pg.errors = errors
            yield pg
        finally:
            ctx.close()


def open_dashboard(page, url: str) -> None:
    page.goto(url)
    page.wait_for_function(f"document.getElementById('phase').textContent === {PHASE!r}", timeout=10_000)
    names = ",".join(repr(s) for s in SERVICES)
    # every service listed, with its health (state column) arrived
    page.wait_for_function(
        f"[{names}].every(s => {{ const r = document.querySelector(`#health tr[data-service='${{s}}']`);"
        " return r && r.cells[2].textContent !== '–'; })", timeout=10_000)


PIXELS_JS = """([id, bg]) => {
  const c = document.getElementById(id);
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  let other = 0; const colours = {};
  for (let i = 0; i < d.length; i += 4) {
    if (d[i + 3] === 0) continue;
    if (bg && d[i] === bg[0] && d[i + 1] === bg[1] && d[i + 2] === bg[2]) continue;
    other++;
    const k = `${d[i]},${d[i + 1]},${d[i + 2]}`; colours[k] = (colours[k] || 0) + 1;
  }
  return {other, total: d.length / 4, colours};
}"""


def test_operator_dashboard_shows_everything_and_abort_reaches_the_bus(vehicle, ground, page, tmp_path):
    gs = ground("operator")
    open_dashboard(page, gs.url)

    assert page.inner_text("#reason").startswith("site 0 proposed")
    assert page.is_visible("#approval"), "awaiting_approval must show the banner"
    vision_row = page.inner_text("#health tr[data-service='vision']")
    assert "degraded" in vision_row and "decode:x: bad tag" in vision_row and "alive" in vision_row
    assert "rx:mapping/in 10.0" in page.inner_text("#health tr[data-service='mapping']")

    # the map: class colours of the published snapshot, and the chosen site (target) in magenta
    page.wait_for_function("document.getElementById('map-info').textContent.includes('19200 points')", timeout=10_000)
    px = page.evaluate(PIXELS_JS, ["map", list(MAP_BG)])
    assert px["other"] > 0.3 * px["total"], f"map canvas mostly background: {px['other']} of {px['total']}"
    for name, rgb in (("grass", "60,180,60"), ("paved", "128,128,128"), ("building", "200,60,60"),
                      ("target", "255,60,172")):
        assert px["colours"].get(rgb, 0) > 20, f"no {name} ({rgb}) pixels on the map"
    assert "★" in page.inner_text("#sites"), "the site at target_m must be marked chosen"
    rows = page.eval_on_selector_all("#sites tbody tr", "rs => rs.map(r => r.lastElementChild.textContent)")
    assert rows == [f"{2.3 - TARGET[2]:.1f}", "unmapped"], f"the way column (top above the site): {rows}"

    # the preview JPEG loaded and the track's rotated rect is drawn over it
    page.wait_for_function("document.getElementById('preview').naturalWidth === 320", timeout=10_000)
    page.wait_for_function("document.getElementById('overlay').width === 320", timeout=5_000)
    ov = page.evaluate(PIXELS_JS, ["overlay", None])
    green = sum(n for k, n in ov["colours"].items() if k.split(",")[:3] == ["0", "255", "0"])
    assert green > 200, f"no track rect on the preview overlay: {ov['colours']}"
    assert "TRACKING" in page.inner_text("#track-info")

    shot = tmp_path / "ground_dashboard.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000
    (REPO / "out").mkdir(exist_ok=True)
    shutil.copy(shot, REPO / "out" / "ground_dashboard.png")

    buttons = page.eval_on_selector_all("#commands button", "bs => bs.map(b => b.dataset.command)")
    assert buttons == ["abort", "hold", "approve", "reject", "return", "land_now", "resume"]
    assert decode_commands(vehicle) == []
    page.click("#cmd-abort")
    got = wait_for(lambda: decode_commands(vehicle), 5.0)
    assert len(got) == 1, got
    key, cmd = got[0]
    assert key == vehicle.keys.gcs_command("abort") and cmd.command == "abort" and cmd.operator == "tester"
    page.wait_for_function("document.getElementById('command-log').textContent.includes('abort: sent')",
                           timeout=5_000)
    assert page.errors == [], page.errors


def test_observer_dashboard_has_no_buttons(vehicle, ground, page):
    gs = ground("observer")
    open_dashboard(page, gs.url)
    assert page.locator("button").count() == 0
    assert not page.is_visible("#commands")
    assert page.errors == [], page.errors
    # even a hand-made request from the page is refused
    status = page.evaluate("""() => fetch('/api/command/abort', {method: 'POST',
        headers: {'Content-Type': 'application/json'}, body: '{}'}).then(r => r.status)""")
    assert status == 403
    time.sleep(0.5)
    assert decode_commands(vehicle) == []
