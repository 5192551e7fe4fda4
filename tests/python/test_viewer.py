"""The browser viewer (`GET /viewer`) in headless Chromium against the release binary: the demo cloud is
predicted and drawn (a screenshot that shows a varied cloud with its sharp points highlighted, and the
DOM's status and point count) and its PLY downloads; the strict CSP refuses nothing the page needs; a
keyed server makes the page ask for the key and then predict with it; a picked XYZ file is read and
predicted; a picked LAZ file goes to the server unread, its PLY answer (geo-referenced: double coordinates in
the hundreds of thousands) is drawn and the download is the LAZ with the predictions added; the mouse orbits
and zooms; the page's PLY reader agrees with the server's on odd layouts.

`GEOATTN_VIEWER_SCREENSHOT=docs/viewer.png` keeps the demo's screenshot (how docs/viewer.png is made).
Without Chromium the tests skip, saying so; `scripts/setup.sh test` installs it.
"""

import base64
import io
import json
import os
import struct
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from conftest import API_KEY
from headless import Browser, find_chromium

REPO = Path(__file__).resolve().parents[2]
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


def drawn_fraction(pixels):
    return (np.abs(pixels - BACKGROUND).max(axis=2) > 24).mean()


def download(page, into):
    """Click the page's download link as a user would; the file it saves in `into`."""
    page.browser.send("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(into)})
    name = page.evaluate("document.getElementById('download').download")
    page.evaluate("document.getElementById('download').click()")
    # Chromium writes NAME.crdownload and renames it once complete.
    deadline = time.monotonic() + 30
    while not (into / name).exists():
        assert time.monotonic() < deadline, f"{name} not downloaded: {list(into.iterdir())}"
        time.sleep(0.1)
    return into / name


def test_demo_is_predicted_and_drawn(server, browser, tmp_path):
    page = browser.open(f"http://{server.http}/viewer?demo=fandisk")
    status = page.wait_for(SETTLED, timeout=180)
    message = page.evaluate("document.getElementById('message').textContent")
    assert status == "done", f"{status}: {message} {page.problems()}"
    assert page.evaluate("document.getElementById('points').dataset.count") == "4000"
    assert page.evaluate("document.getElementById('points').textContent") == "4,000"
    sharp = int(page.evaluate("document.getElementById('sharp-count').textContent").replace(",", ""))
    assert 0 < sharp < 4000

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

    assert page.evaluate("document.getElementById('download').hidden") is False
    saved = download(page, tmp_path)
    assert saved.name == "fandisk.ga.ply"
    ply = saved.read_bytes()
    header = ply[:ply.index(b"end_header\n")].decode()
    assert "element vertex 4000" in header and "property float nx" in header and "sharp_probability" in header
    assert len(ply) == len(header) + len("end_header\n") + 4000 * (12 + 12 + 5)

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
    before = canvas_pixels(page, page.screenshot())
    assert drawn_fraction(before) > 0.01

    # A drag orbits the cloud; the wheel brings it closer.
    rect = page.evaluate("(({x, y, width, height}) => ({x, y, width, height}))"
                         "(document.getElementById('view').getBoundingClientRect())")
    x, y = rect["x"] + rect["width"] / 2, rect["y"] + rect["height"] / 2
    mouse = lambda kind, x, y, **extra: page.send("Input.dispatchMouseEvent", {"type": kind, "x": x, "y": y, **extra})
    mouse("mousePressed", x, y, button="left", buttons=1, clickCount=1)
    for step in range(1, 11):
        mouse("mouseMoved", x + 15 * step, y + 4 * step, button="left", buttons=1)
    mouse("mouseReleased", x + 150, y + 40, button="left", buttons=0, clickCount=1)
    orbited = canvas_pixels(page, page.screenshot())
    assert (np.abs(orbited - before).max(axis=2) > 24).mean() > 0.02, "the view changed"
    mouse("mouseWheel", x, y, deltaX=0, deltaY=-400)
    zoomed = canvas_pixels(page, page.screenshot())
    assert drawn_fraction(zoomed) > 1.3 * drawn_fraction(orbited)
    assert page.problems() == []


def test_a_picked_xyz_file_is_read_and_predicted(server, browser):
    page = browser.open(f"http://{server.http}/viewer")
    page.wait_for("document.body?.dataset.status === 'idle'")
    node = page.send("DOM.querySelector", {"nodeId": page.send("DOM.getDocument")["root"]["nodeId"], "selector": "#file"})
    page.send("DOM.setFileInputFiles", {"nodeId": node["nodeId"], "files": [str(REPO / "tests/data/fandisk-4k.xyz")]})
    page.wait_for("document.body.dataset.status === 'loaded'")
    assert page.evaluate("document.getElementById('points').dataset.count") == "4000"
    page.evaluate("document.getElementById('model').value = 'pca'; document.getElementById('predict').click()")
    assert page.wait_for(SETTLED) == "done", page.evaluate("document.getElementById('message').textContent")
    assert page.evaluate("document.getElementById('download').download") == "fandisk-4k.pca.ply"
    assert page.problems() == []


def test_a_picked_laz_file_is_sent_whole_drawn_and_downloaded_as_laz(server, browser, tmp_path):
    laz = REPO.parent / "shared" / "data" / "scanner_files" / "las" / "autzen.laz"
    if not laz.exists():
        pytest.skip(f"no scanner test files at {laz.parent}")
    page = browser.open(f"http://{server.http}/viewer")
    page.wait_for("document.body?.dataset.status === 'idle'")
    node = page.send("DOM.querySelector", {"nodeId": page.send("DOM.getDocument")["root"]["nodeId"], "selector": "#file"})
    page.send("DOM.setFileInputFiles", {"nodeId": node["nodeId"], "files": [str(laz)]})
    page.wait_for("document.body.dataset.status === 'loaded'")
    assert page.evaluate("document.getElementById('points').textContent") == "–", "not read in the page"
    page.evaluate("document.getElementById('model').value = 'pca'; document.getElementById('predict').click()")
    assert page.wait_for(SETTLED) == "done", page.evaluate("document.getElementById('message').textContent")
    assert page.evaluate("document.getElementById('points').dataset.count") == "106"
    # 106 points of 5 px, spread over the view although their coordinates are ~640,000 and ~850,000 feet.
    drawn = np.abs(canvas_pixels(page, page.screenshot()) - BACKGROUND).max(axis=2) > 24
    rows, cols = np.nonzero(drawn)
    assert drawn.sum() > 500 and np.ptp(cols) > 0.3 * drawn.shape[1], f"{drawn.sum()} pixels drawn"

    assert page.evaluate("document.getElementById('download').textContent") == "Download the predicted LAZ"
    saved = download(page, tmp_path)
    assert saved.name == "autzen.pca.laz"
    laspy = pytest.importorskip("laspy")
    answer = laspy.read(str(saved))
    assert len(answer.points) == 106 and "NormalX" in answer.point_format.dimension_names
    assert "gps_time" in answer.point_format.dimension_names, "the input's dimensions kept"
    assert page.problems() == []


def test_the_page_reads_ply_as_the_server_does(server, browser):
    """cloud.js on the PLY layouts the server's reader is tested with: ASCII with extra properties and a face
    element after the vertices, and big-endian doubles after a face element, CRLF header lines."""
    ascii_ply = (b"ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 3\nproperty float x\nproperty float y\n"
                 b"property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
                 b"end_header\n0 0 0 255\n1 0 0 0\n0 1 0.5 7\n3 0 1 2\n")
    binary_ply = (b"ply\r\nformat binary_big_endian 1.0\r\nelement face 1\r\nproperty list uchar int vertex_indices\r\n"
                  b"element vertex 2\r\nproperty double x\r\nproperty int id\r\nproperty double y\r\nproperty double z\r\n"
                  b"end_header\r\n" + struct.pack(">B3i", 3, 0, 1, 1)
                  + struct.pack(">didd", 1.5, 7, 2.0, -3.0) + struct.pack(">didd", 4.0, 8, 5.0, 6.25))
    # The server's answer for a multi-scan, geo-referenced E57: double x y z far from zero, a `scan` after them.
    scans_ply = (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\n"
                 b"property double z\nproperty uint scan\nproperty float nx\nproperty float ny\nproperty float nz\n"
                 b"end_header\n" + struct.pack("<dddI3f", 636083.125, 6724200.5, 10.25, 0, 0, 0, 1)
                 + struct.pack("<dddI3f", 636084.0, 6724201.0, 11.0, 1, 1, 0, 0))
    truncated = ascii_ply.replace(b"vertex 3", b"vertex 30")
    page = browser.open(f"http://{server.http}/viewer")
    page.wait_for("document.body?.dataset.status === 'idle'")
    read = lambda data: page.evaluate(f"""import('./viewer/cloud.js').then(({{ parseCloud }}) => {{
        const bytes = Uint8Array.from(atob({json.dumps(base64.b64encode(data).decode())}), c => c.charCodeAt(0));
        try {{ return Array.from(parseCloud(bytes).positions); }} catch (e) {{ return e.message; }}
    }})""")
    assert read(ascii_ply) == [0, 0, 0, 1, 0, 0, 0, 1, 0.5]
    assert read(binary_ply) == [1.5, 2, -3, 4, 5, 6.25]
    assert read(scans_ply) == [636083.125, 6724200.5, 10.25, 636084, 6724201, 11], "kept in double"
    assert read(b"1 2 3\n# a comment\n\n4,5,6,7\n") == [1, 2, 3, 4, 5, 6]
    assert "ends before" in read(truncated)
    assert "not a number" in read(b"1 2 x\n")
