"""The browser viewer (`GET /viewer`) in headless Chromium against the release binary: the demo cloud is
predicted and drawn (a screenshot that shows a varied cloud with its sharp points highlighted, and the
DOM's status and point count), the strict CSP refuses nothing the page needs, and a keyed server makes
the page ask for the key and then predict with it.

`GEOATTN_VIEWER_SCREENSHOT=docs/viewer.png` keeps the demo's screenshot (how docs/viewer.png is made).
Without Chromium the tests skip, saying so; `scripts/setup.sh test` installs it.
"""

import io
import os
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import API_KEY
from headless import Browser, find_chromium

CHROMIUM = find_chromium()
pytestmark = pytest.mark.skipif(
    CHROMIUM is None, reason="VIEWER NOT TESTED: no chromium on PATH (apt-get install chromium, or scripts/setup.sh test)")

# render.js's BACKGROUND, in 8-bit.
BACKGROUND = np.array([21, 24, 29])
SETTLED = "['done', 'error'].includes(document.body?.dataset.status) && document.body.dataset.status"


@pytest.fixture(scope="module")
def browser():
    with Browser(CHROMIUM) as b:
        yield b


def canvas_pixels(page, png):
    """The canvas's part of a screenshot, as an (h, w, 3) int array."""
    rect = page.evaluate("(({x, y, width, height}) => ({x, y, width, height}))"
                         "(document.getElementById('view').getBoundingClientRect())")
    image = Image.open(io.BytesIO(png)).convert("RGB")
    box = tuple(round(v) for v in (rect["x"], rect["y"], rect["x"] + rect["width"], rect["y"] + rect["height"]))
    return np.asarray(image.crop(box)).astype(int)


def test_demo_is_predicted_and_drawn(server, browser):
    page = browser.open(f"http://{server.http}/viewer?demo=fandisk")
    status = page.wait_for(SETTLED, timeout=180)
    message = page.evaluate("document.getElementById('message').textContent")
    assert status == "done", f"{status}: {message} {page.problems()}"
    assert page.evaluate("document.getElementById('points').dataset.count") == "4000"
    assert page.evaluate("document.getElementById('points').textContent") == "4,000"
    sharp = int(page.evaluate("document.getElementById('sharp-count').textContent").replace(",", ""))
    assert 0 < sharp < 4000
    assert page.evaluate("document.getElementById('download').href").startswith("blob:")
    assert page.evaluate("document.getElementById('download').hidden") is False

    png = page.screenshot()
    if os.environ.get("GEOATTN_VIEWER_SCREENSHOT"):
        Path(os.environ["GEOATTN_VIEWER_SCREENSHOT"]).write_bytes(png)
    pixels = canvas_pixels(page, png)
    h, w, _ = pixels.shape
    drawn = np.abs(pixels - BACKGROUND).max(axis=2) > 24
    # 4,000 points of 5 px and more: a few percent of the canvas, not a blank one nor a filled one.
    assert 0.01 < drawn.mean() < 0.6, f"{drawn.mean():.4f} of the canvas drawn"
    rows, cols = np.nonzero(drawn)
    assert np.ptp(rows) > 0.3 * h and np.ptp(cols) > 0.3 * w, "the cloud fills a good part of the view"
    colours = {tuple(c) for c in (pixels[drawn] // 16).tolist()}
    assert len(colours) > 40, f"coloured by normal: many colours, got {len(colours)}"
    # The highlight red (colors.js SHARP) is more saturated than any normal's colour can be.
    r, g, b = (pixels[..., c] for c in range(3))
    highlighted = (r > 150) & (g < 0.2 * r) & (b < 0.25 * r)
    assert highlighted.sum() > 200, f"{highlighted.sum()} pixels of sharp-point red"
    assert page.problems() == [], "console errors or CSP refusals"


def test_keyed_server_asks_for_the_key_then_predicts(keyed_server, browser):
    page = browser.open(f"http://{keyed_server.http}/viewer?demo=fandisk&model=pca")
    # The page and the demo load without the key; the prediction does not.
    assert page.wait_for(SETTLED, timeout=60) == "error"
    assert page.evaluate("document.body.dataset.error") == "unauthorized"
    assert "API key" in page.evaluate("document.getElementById('message').textContent")

    page.evaluate(f"""(() => {{
        const key = document.getElementById('key');
        key.value = {API_KEY!r};
        key.dispatchEvent(new Event('change'));
        document.getElementById('predict').click();
    }})()""")
    status = page.wait_for("document.body.dataset.status === 'done' || document.body.dataset.error", timeout=60)
    message = page.evaluate("document.getElementById('message').textContent")
    assert status is True, f"{status}: {message}"
    assert page.evaluate("document.getElementById('points').dataset.count") == "4000"
    # Once the key is given, the page lists the served models.
    assert "pca" in page.evaluate("[...document.getElementById('model').options].map(o => o.value)")
    # The only refusals are the two asked without the key: /v1/models at start and the first prediction.
    problems = page.problems()
    assert len(problems) == 2 and all("401" in p for p in problems), problems


def test_glyphs_and_probability_colouring_draw_without_errors(server, browser):
    page = browser.open(f"http://{server.http}/viewer?demo=fandisk&model=pca&colour=sharp&glyphs=1")
    assert page.wait_for(SETTLED, timeout=60) == "done"
    assert page.evaluate("document.getElementById('colour').value") == "sharp"
    pixels = canvas_pixels(page, page.screenshot())
    assert (np.abs(pixels - BACKGROUND).max(axis=2) > 24).mean() > 0.01
    assert page.problems() == []
