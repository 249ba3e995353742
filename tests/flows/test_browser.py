"""The report and the interactive viewer in headless Chromium: no console errors, pictures that
are not blank (pixel statistics), and a slider that changes the frame.

Needs Debian's chromium (the set-up installs it) and playwright (a dev dependency). Without them
the tests are skipped, unless LIGHT_HOI_REQUIRE_BROWSER=1 (CI), which turns a skip into a failure.
Set LIGHT_HOI_SCREENSHOTS=DIR to keep the screenshots.
"""

import io
import os
from pathlib import Path

import numpy as np
import pytest

from flows.cli import main
from pipeline.shards.dataset import Dataset

CHROMIUM = os.environ.get("LIGHT_HOI_CHROMIUM", "/usr/bin/chromium")
# for a closed network: no background connections, no QUIC, no GPU, no sandbox (root in CI)
FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync"]


def _unavailable() -> str | None:
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        return "playwright is not installed (pip install -e '.[dev]')"
    if not os.access(CHROMIUM, os.X_OK):
        return f"no Chromium at {CHROMIUM} (apt-get install chromium, or set LIGHT_HOI_CHROMIUM)"
    return None


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    why = _unavailable()
    if why:
        if os.environ.get("LIGHT_HOI_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests required: {why}")
        pytest.skip(why)
    from playwright.sync_api import sync_playwright

    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, args=FLAGS, headless=True,
                                                   viewport={"width": 1280, "height": 900})
        yield ctx
        ctx.close()


def _open(ctx, path: Path):
    page = ctx.new_page()
    errors: list[str] = []
    page.on("console", lambda m: errors.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning") else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
    page.goto(path.as_uri())
    page.wait_for_load_state("load")
    return page, errors


def _pixels(png: bytes) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _not_blank(img: np.ndarray, min_std: float = 8.0, min_fraction: float = 0.03) -> tuple[float, float]:
    """(luminance std, fraction of pixels away from the most common colour), asserted large enough."""
    lum = img @ np.array([0.299, 0.587, 0.114])
    flat = img.reshape(-1, 3)
    packed = (flat[:, 0].astype(np.int64) << 16) | (flat[:, 1].astype(np.int64) << 8) | flat[:, 2]
    colours, counts = np.unique(packed, return_counts=True)  # one int per pixel: no row-wise sort
    top = int(colours[counts.argmax()])  # the most common colour
    background = np.array([top >> 16, (top >> 8) & 255, top & 255])
    away = float((np.abs(flat - background).sum(1) > 30).mean())
    assert lum.std() > min_std and away > min_fraction, f"blank picture: std {lum.std():.1f}, {away:.1%} non-background"
    return float(lum.std()), away


def _changed(a: np.ndarray, b: np.ndarray) -> float:
    """Fraction of pixels whose colour differs by more than 30 (summed over RGB)."""
    return float((np.abs(a - b).sum(-1) > 30).mean())


def _keep(name: str, png: bytes) -> None:
    folder = os.environ.get("LIGHT_HOI_SCREENSHOTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        (Path(folder) / name).write_bytes(png)


def test_report_renders_without_errors_and_its_pictures_are_not_blank(browser, augmented_dataset):
    page, errors = _open(browser, augmented_dataset / "out" / "reports" / "index.html")
    full = page.screenshot(full_page=True)
    _keep("report.png", full)
    _not_blank(_pixels(full))
    # every picture decoded: thumbnails as <img>, keyframe strips as CSS backgrounds
    sizes = page.eval_on_selector_all("img", "els => els.map(e => [e.complete, e.naturalWidth, e.naturalHeight])")
    assert sizes and all(ok and w > 0 and h > 0 for ok, w, h in sizes)
    strips = page.locator("div.pic")
    assert strips.count() >= 1
    for k in range(min(strips.count(), 3)):
        shot = strips.nth(k).screenshot()
        _keep(f"report-worst-{k}.png", shot)
        _not_blank(_pixels(shot))
        # the object is in the picture: pixels of its (shaded) orange
        px = _pixels(shot)
        assert ((px[..., 0] - px[..., 2] > 60) & (px[..., 0] > 90)).sum() > 30
    thumb = page.locator("#gallery img").first.screenshot()
    _not_blank(_pixels(thumb))
    assert page.locator("#checks .badge").count() >= 10
    assert not errors, errors
    page.close()


def test_viewer_plays_and_its_slider_changes_the_frame(browser, augmented_dataset, tmp_path):
    from pipeline.records import records_from_table

    ds = str(augmented_dataset / "out")
    # the augmented sequence whose first and last frames are farthest apart (body and object), so
    # that the two frames must look different (another may end where it began)
    rows = [r for r in records_from_table(Dataset.open(ds).read("sequences")) if r.provenance.kind == "augmented"]
    sid = max(rows, key=lambda r: np.abs(r.joints[-1] - r.joints[0]).max() + np.abs(r.obj_t[-1] - r.obj_t[0]).max()
              ).sequence_id
    out = tmp_path / "view.html"
    assert main(["view", ds, sid, "--out", str(out)]) == 0
    page, errors = _open(browser, out)
    page.wait_for_selector("body[data-ready='1']")
    frames = page.evaluate("window.hoiViewer.frames")
    canvas = page.locator("#view")
    first = canvas.screenshot()
    _keep("viewer-first.png", first)
    _not_blank(_pixels(first))
    assert page.inner_text("#label").startswith(f"frame 1 / {frames}")

    # the slider, as a user moves it: keyboard on the focused range input
    slider = page.locator("#frame")
    slider.focus()
    page.keyboard.press("End")
    assert page.evaluate("document.body.dataset.frame") == str(frames - 1)
    assert page.inner_text("#label").startswith(f"frame {frames} / {frames}")
    last = canvas.screenshot()
    _keep("viewer-last.png", last)
    changed = _changed(_pixels(first), _pixels(last))
    assert changed > 0.002, f"the picture did not change with the slider ({changed:.2%} of pixels)"
    page.keyboard.press("Home")
    assert page.evaluate("document.body.dataset.frame") == "0"
    again = _changed(_pixels(first), _pixels(canvas.screenshot()))
    assert again < 0.1 * changed, f"frame 0 drawn twice differs in {again:.2%} of pixels"

    # play, then pause: the frame advances while playing and stays when paused
    page.click("#play")
    # 5 frames at the sequence's rate take well under a second; a loaded 2-core machine may need far more
    page.wait_for_function("window.hoiViewer.frame() >= 5", timeout=60_000)
    assert page.inner_text("#play") == "Pause"
    page.click("#play")
    held = page.evaluate("window.hoiViewer.frame()")
    # 20 of the page's own animation frames (the clock the viewer plays by), not wall-clock time:
    # while playing, that many would advance it by several frames
    page.evaluate("() => new Promise(done => { let n = 0; const f = () => (++n >= 20 ? done(n) : "
                  "requestAnimationFrame(f)); requestAnimationFrame(f); })")
    assert page.evaluate("window.hoiViewer.frame()") == held and page.inner_text("#play") == "Play"
    assert not errors, errors
    page.close()


def _share(img: np.ndarray, colour, spread: float = 0.04) -> float:
    """Fraction of pixels that are ``colour`` shaded (scaled by one factor in [0.35, 1.02] for all
    three channels, within ``spread``): the flat shading of a face of that colour."""
    r = img / np.asarray(colour, float)
    return float(((r.max(-1) - r.min(-1) < spread) & (r.mean(-1) > 0.35) & (r.mean(-1) < 1.02)).mean())


def test_viewer_draws_the_body_surface_when_given_smplh_models(browser, tiny_dataset, tmp_path):
    """With --smplh-dir (a made-up model: a blob of skin per joint), the page draws the body's
    surface in the body colour and no bones; the skeleton page of the same row draws bones."""
    import sys

    sys.path.insert(0, str(Path(__file__).parents[1] / "pipeline"))
    from made_up_smplh import write_smplh_model

    from pipeline.render import BODY, LEFT

    import smplx  # noqa: F401  a dev dependency: a broken install fails, it does not skip
    write_smplh_model(tmp_path / "models", "neutral")
    sid = Dataset.open(str(tiny_dataset)).read("sequences", columns=["sequence_id"]).column(0)[0].as_py()
    shots = {}
    for name, extra in (("skeleton", []), ("body", ["--smplh-dir", str(tmp_path / "models")])):
        out = tmp_path / f"{name}.html"
        assert main(["view", str(tiny_dataset), sid, "--out", str(out), *extra]) == 0
        page, errors = _open(browser, out)
        page.wait_for_selector("body[data-ready='1']")
        shots[name] = _pixels(page.locator("#view").screenshot())
        _keep(f"viewer-{name}.png", page.locator("#view").screenshot())
        _not_blank(shots[name], min_fraction=0.01)
        if name == "body":
            assert "body: SMPL-H fitted to the joints" in page.inner_text("body")
            page.locator("#frame").focus()
            page.keyboard.press("End")
            assert _changed(shots[name], _pixels(page.locator("#view").screenshot())) > 0.001
        assert not errors, errors
        page.close()
    assert _share(shots["body"], BODY) > 0.002 and _share(shots["skeleton"], BODY) < 0.0005
    assert _share(shots["skeleton"], LEFT) > 0.002 and _share(shots["body"], LEFT) < 0.0005
