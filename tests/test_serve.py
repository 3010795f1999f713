"""`vismpc serve` (the browser page) and Rerun recordings: the page driven in a real browser
(Playwright + Debian's chromium, which `make test`'s set-up installs), its input checks, a stop
hook and a `.rrd` recording read back with the SDK's reader."""

import json
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from vismpc.control import Hook
from vismpc.errors import ConfigError
from vismpc.serve.app import MAX_UPLOAD_BYTES, Server, _pixels, decode_upload, find_models

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
SNA = "assets/demo/sna-angled"


def png_bytes(image: np.ndarray) -> bytes:
    import io

    import imageio.v3 as iio

    buf = io.BytesIO()
    iio.imwrite(buf, image, extension=".png")
    return buf.getvalue()


# ---- input checks, no browser -------------------------------------------------------------------
def test_uploads_are_checked_for_size_type_and_shape():
    good = np.zeros((64, 64, 3), np.uint8)
    assert decode_upload(png_bytes(good), "image/png", (64, 64)).shape == (64, 64, 3)
    with pytest.raises(ConfigError, match="the limit is 2 MB"):
        decode_upload(b"\x89PNG\r\n\x1a\n" + bytes(MAX_UPLOAD_BYTES), "image/png", (64, 64))
    with pytest.raises(ConfigError, match="must be a PNG or JPEG"):
        decode_upload(b"hello, not an image", "image/png", (64, 64))
    with pytest.raises(ConfigError, match="must be a PNG or JPEG"):
        decode_upload(png_bytes(good), "text/plain", (64, 64))
    with pytest.raises(ConfigError, match="could not be read"):
        decode_upload(b"\x89PNG\r\n\x1a\n" + b"broken" * 10, "image/png", (64, 64))
    with pytest.raises(ConfigError, match="the camera's 64x64 view, got 32x48"):
        decode_upload(png_bytes(np.zeros((32, 48, 3), np.uint8)), "image/png", (64, 64))


@pytest.mark.slow
def test_clicks_outside_the_image_and_bad_requests_are_refused(tmp_path):
    assert _pixels({"goals": [[0, 63]]}, "goals", (64, 64)) == [(0.0, 63.0)]
    with pytest.raises(ConfigError, match="outside the 64x64 image: click inside the image"):
        _pixels({"goals": [[64.5, 3]]}, "goals", (64, 64))
    with pytest.raises(ConfigError, match="click 1 to 4 designated"):
        _pixels({}, "designated", (64, 64))
    with pytest.raises(ConfigError, match=r"each pixel is \[row, col\]"):
        _pixels({"goals": [["a", 3]]}, "goals", (64, 64))
    server = Server([ROOT / "assets"], tmp_path)
    with pytest.raises(ConfigError, match="no video model '../etc/passwd'"):
        server.start({"method": "video", "model": "../etc/passwd", "designated": [[30, 40]], "goals": [[24, 44]]})
    with pytest.raises(ConfigError, match="seed must be a whole number"):
        server.start({"method": "video", "model": SNA, "seed": -1})
    with pytest.raises(ConfigError, match="unknown tracker"):
        server.start({"method": "video", "model": SNA, "designated": [[30, 40]], "goals": [[24, 44]],
                      "tracker": "psychic"})
    with pytest.raises(ConfigError, match="unknown method"):
        server.start({"method": "telepathy"})
    assert not server.runs  # nothing started


def test_the_catalogue_lists_the_shipped_models_by_name_only(tmp_path):
    models = find_models([ROOT / "assets", tmp_path / "missing"])
    assert models[SNA]["kind"] == "video" and models["assets/demo/top-down-sds"]["kind"] == "keypoints"
    assert models["assets/demo/registration-angled"]["kind"] == "registration"
    assert not any(k.startswith("assets/demo/top-down-sds/") for k in models)  # the parts are not models


class StopAfter(Hook):
    def __init__(self, n):
        self.n, self.steps = n, 0

    def on_step(self, event):
        self.steps += 1

    def wants_stop(self):
        return self.steps >= self.n


@pytest.mark.slow
def test_a_hook_stops_an_episode_and_a_recording_holds_every_step(tmp_path):
    from vismpc.api import SHIPPED_VIDEO, plan_clicked_task
    from vismpc.mpc import PlanSettings
    from vismpc.recording import read_recording

    settings = PlanSettings(population=8, elites=2, iterations=1, blocks=2, repeat=3, plans=3)
    stop = StopAfter(4)  # in the second plan's block
    r = plan_clicked_task(SHIPPED_VIDEO, (30.0, 40.0), (24.0, 44.0), tmp_path / "p.gif", seed=5, settings=settings,
                          device="cpu", hooks=[stop], record=tmp_path / "p.rrd")
    assert stop.steps == 4 and len(r["tracked_final_dist_px"]) == 1
    rows = read_recording(tmp_path / "p.rrd")
    assert rows["/camera/angled_south"] == 1 + 4  # the reset image and one per real step
    assert rows["/plan/cost"] == 2 and rows["/action/0"] == 4
    assert rows["/camera/angled_south/true_designated"] == 5 and rows["/world/true_objects"] == 5
    horizon = settings.blocks * settings.repeat
    assert {f"/prediction/angled_south/h{k}" for k in range(horizon)} <= set(rows)
    assert {f"/heatmap/angled_south/p0/h{k}" for k in range(horizon)} <= set(rows)
    assert rows["/camera/angled_south/designated"] == rows["/camera/angled_south/goal"] == 2
    with pytest.raises(ConfigError, match="ends in .rrd"):
        plan_clicked_task(SHIPPED_VIDEO, (30.0, 40.0), (24.0, 44.0), tmp_path / "q.gif", seed=5, settings=settings,
                          device="cpu", record=tmp_path / "q.txt")


# ---- the page in a real browser -----------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def page_url(tmp_path_factory):
    """`vismpc serve` as a user starts it, on a free port, until the module's tests end."""
    if CHROMIUM is None:  # `make test` installs it: a missing browser is a failure, never a skip
        pytest.fail("no chromium: run `make test`, which installs Debian's chromium (scripts/install_system_deps.sh)")
    import playwright  # noqa: F401  (a dev dependency: `make setup` installs it)
    out, port = tmp_path_factory.mktemp("serve"), free_port()
    proc = subprocess.Popen([sys.executable, "-m", "vismpc", "serve", "--port", str(port), "--out", str(out),
                             "--models", str(ROOT / "assets"), "--device", "cpu"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    for _ in range(240):
        try:
            urllib.request.urlopen(url + "/api/catalogue", timeout=10)  # its first answer imports the models' code
            break
        except OSError:  # refused, reset or timed out while the server starts
            if proc.poll() is not None:
                pytest.fail(f"vismpc serve exited: {proc.stdout.read().decode()[-2000:]}")
            time.sleep(0.25)
    yield url
    proc.terminate()
    proc.wait(10)


@pytest.fixture()
def page(page_url):
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        tab = browser.new_page(viewport={"width": 1400, "height": 900})
        tab.set_default_timeout(120_000)  # a loaded 2-core CI machine answers slowly
        errors = []
        tab.on("pageerror", lambda exc: errors.append(str(exc)))
        tab.goto(page_url)
        tab.wait_for_function("document.getElementById('camera-name').textContent.length > 0")
        yield tab
        browser.close()
        assert not errors, f"the page's script failed: {errors}"


def click_pixel(page, selector, row, col, scale=5):
    page.locator(selector).click(position={"x": (col + 0.5) * scale, "y": (row + 0.5) * scale})


@pytest.mark.slow
@pytest.mark.browser
def test_clicking_a_task_and_running_it_matches_the_episode_json(page, page_url, tmp_path):
    assert page.input_value("#model") == SNA
    click_pixel(page, "#scene-canvas", 30, 40)
    assert "now click its goal" in page.inner_text("#message")
    click_pixel(page, "#scene-canvas", 24, 44)
    page.fill("#population", "16")
    page.fill("#iterations", "1")
    page.fill("#plans", "2")
    page.click("#run")
    page.wait_for_selector("#downloads a", timeout=180_000)
    assert page.inner_text("#message").startswith("done: 6 steps")
    href = page.locator("#downloads a", has_text="episode.json").get_attribute("href")
    episode = json.load(urllib.request.urlopen(page_url + href))
    summary = episode["summary"]
    assert summary["designated"] == [[30.0, 40.0]] and summary["goals"] == [[24.0, 44.0]]
    assert page.inner_text("#step-count") == str(summary["steps"]) == "6"
    assert page.inner_text("#final-distance") == f"{summary['final_distance']:.2f} px"
    assert [e["type"] for e in episode["events"]].count("plan") == 2
    assert page.get_attribute("#prediction", "src").startswith("data:image/png;base64,")
    gif = urllib.request.urlopen(page_url + page.locator("#downloads a", has_text="episode.gif").get_attribute("href"))
    assert gif.read(6) == b"GIF89a"
    page.screenshot(path=str(tmp_path / "serve.png"), full_page=True)
    assert (tmp_path / "serve.png").stat().st_size > 20_000


@pytest.mark.slow
@pytest.mark.browser
def test_the_page_shows_a_message_for_bad_uploads_and_clicks_and_stops_a_run(page, tmp_path):
    page.locator("#stage").click(position={"x": 5, "y": 5})  # the grey margin around the image
    assert page.inner_text("#message") == "click inside the image"
    big = tmp_path / "big.png"
    big.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(3 * 1024 * 1024))
    page.set_input_files("#goal-upload", str(big))
    page.wait_for_function("document.getElementById('message').textContent.includes('limit')")
    assert "the limit is 2 MB" in page.inner_text("#message")
    text = tmp_path / "notes.png"
    text.write_text("not an image at all")
    page.set_input_files("#goal-upload", str(text))
    page.wait_for_function("document.getElementById('message').textContent.includes('PNG or JPEG')")
    small = tmp_path / "small.png"
    small.write_bytes(png_bytes(np.zeros((10, 10, 3), np.uint8)))
    page.set_input_files("#goal-upload", str(small))
    page.wait_for_function("document.getElementById('message').textContent.includes('64x64')")
    assert page.is_hidden("#goal-panel")
    page.click("#run")
    assert page.inner_text("#message") == "click a designated pixel and its goal first"
    click_pixel(page, "#scene-canvas", 30, 40)
    click_pixel(page, "#scene-canvas", 24, 44)
    page.fill("#population", "8")
    page.fill("#iterations", "1")
    page.fill("#plans", "40")
    page.click("#run")
    page.wait_for_function("Number(document.getElementById('step-count').textContent) >= 1", timeout=120_000)
    page.click("#stop")
    page.wait_for_selector("#downloads a", timeout=120_000)
    assert page.inner_text("#message").startswith("stopped: ")
    assert int(page.inner_text("#step-count")) < 40 * 3


@pytest.mark.slow
@pytest.mark.browser
def test_planning_towards_uploaded_goal_images_from_the_page(page, page_url, tmp_path):
    from vismpc.api import random_scene_images

    files = []
    for i, image in enumerate(random_scene_images(3, seed=7)):
        files.append(tmp_path / f"goal{i}.png")
        files[-1].write_bytes(png_bytes(image))
    page.select_option("#method", "goals")
    page.wait_for_selector("#goals-options:not([hidden])")
    page.set_input_files("#goal-set-upload", [str(f) for f in files])
    page.wait_for_function("document.querySelectorAll('#goal-thumbs img').length === 3")
    page.select_option("#scorer", "distance")
    page.fill("#population", "8")
    page.fill("#iterations", "1")
    page.fill("#plans", "2")
    page.click("#run")
    page.wait_for_selector("#downloads a", timeout=180_000)
    href = page.locator("#downloads a", has_text="episode.json").get_attribute("href")
    summary = json.load(urllib.request.urlopen(page_url + href))["summary"]
    assert summary["method"] == "goals" and summary["goal_images"] == 3 and summary["scorer"] == "distance"
    assert page.inner_text("#step-count") == str(summary["steps"]) == "6"
    assert page.get_attribute("#prediction", "src").startswith("data:image/png;base64,")


def test_goal_image_requests_are_checked(tmp_path):
    server = Server([ROOT / "assets"], tmp_path)
    base = {"method": "goals", "model": SNA, "scorer": "distance"}
    with pytest.raises(ConfigError, match="upload 2 to 10 goal images"):
        server.start({**base, "goal_images": ["a"]})
    with pytest.raises(ConfigError, match="no longer on the server"):
        server.start({**base, "goal_images": [["not", "an", "id"], "b"]})
    with pytest.raises(ConfigError, match="unknown goal scorer"):
        server.start({**base, "scorer": "vibes"})
    with pytest.raises(ConfigError, match="no longer on the server"):
        server.start({"method": "video", "model": SNA, "designated": [[30, 40]], "goals": [[24, 44]],
                      "goal_image": {"x": 1}})
    assert not server.runs
