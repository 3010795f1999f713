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

from asgi_client import Asgi, big_png
from vismpc.control import Hook
from vismpc.errors import ConfigError
from vismpc.serve.app import (
    MAX_JSON_BYTES,
    MAX_UPLOAD_BYTES,
    Server,
    _pixels,
    decode_upload,
    find_models,
    make_app,
    parse_request,
    query_int,
)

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
    with pytest.raises(ConfigError, match="not a readable image"):
        decode_upload(b"\x89PNG\r\n\x1a\n" + b"broken" * 10, "image/png", (64, 64))
    with pytest.raises(ConfigError, match="must be a 64x64 RGB image of the camera's view, got 32x48"):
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


# ---- malformed requests over HTTP: a 4xx with one line, never a 500 ----------------------------
@pytest.fixture(scope="module")
def served(tmp_path_factory):
    server = Server([ROOT / "assets"], tmp_path_factory.mktemp("served"))
    return server, Asgi(make_app(server))


def refused(answer: tuple, status: int, message: str) -> str:
    code, body, _ = answer
    assert code == status and message in body["error"] and "\n" not in body["error"], answer
    return body["error"]


def run_request(served, text: str | bytes, status: int = 400, message: str = "") -> str:
    server, call = served
    data = text.encode() if isinstance(text, str) else text
    out = refused(call("POST", "/api/run", body=data, headers={"content-type": "application/json"}), status,
                  message)
    assert not server.runs  # nothing started
    return out


def test_non_finite_and_overflowing_numbers_in_a_run_request_are_refused(served, caplog):
    base = '{"method": "video", "model": "' + SNA + '", "designated": [[30, 40]], "goals": [[24, 44]], '
    for number in ("NaN", "Infinity", "-Infinity"):
        run_request(served, base + f'"seed": {number}}}', message="numbers must be finite")
    run_request(served, base + '"seed": 1e999}', message="out of range")
    run_request(served, base + '"population": -1e999}', message="out of range")
    run_request(served, base + '"seed": ' + "9" * 5000 + "}", message="5000-digit number")
    run_request(served, base.replace("[[30, 40]]", "[[1" + "0" * 400 + ", 40]]") + '"seed": 1}',
                message="401-digit number")
    run_request(served, base.replace("[[30, 40]]", "[[1e308, 40]]") + '"seed": 1}', message="outside the 64x64")
    run_request(served, base + '"seed": 2.5}', message="seed must be a whole number")
    run_request(served, base + '"seed": true}', message="seed must be a whole number")
    run_request(served, base.replace("[[30, 40]]", "[[true, 40]]") + '"seed": 1}', message="two finite numbers")
    run_request(served, base.replace("[[30, 40]]", "5") + '"seed": 1}', message="click 1 to 4 designated")
    run_request(served, base + '"record": "yes"}', message="record must be true or false")
    run_request(served, '{"method": ["video"]}', message="unknown method")
    run_request(served, base + '"tracker": {"a": 1}}', message="unknown tracker")
    run_request(served, '{"method": "video", "sneaky": 1}', message="unknown field 'sneaky'")
    run_request(served, b'{"method": "\xff"}', message="not UTF-8 JSON")
    run_request(served, '[1, 2]', message="must be a JSON object")
    run_request(served, '{"method": ', message="not JSON")
    assert not [r for r in caplog.records if r.levelname in ("ERROR", "CRITICAL")]
    # direct callers of the checks: non-finite values never reach int() (ValueError / OverflowError)
    with pytest.raises(ConfigError, match="seed must be a whole number"):
        Server.start(served[0], {"method": "video", "seed": float("nan")})
    with pytest.raises(ConfigError, match="two finite numbers"):
        _pixels({"goals": [[float("inf"), 3]]}, "goals", (64, 64))


def test_a_deeply_nested_run_request_is_refused(served):
    run_request(served, '{"method": ' + "[" * 9 + "]" * 9 + "}", message="nested over 8 deep")
    run_request(served, "[" * 30_000 + "]" * 30_000, message="nested over 8 deep")  # json: RecursionError
    run_request(served, '{"method": "[[[[[[[[[[[[", "model": "\\"[[[[[[[[[["}', message="unknown method")  # strings
    assert parse_request(b'{"designated": [[1, 2], [3, 4]]}') == {"designated": [[1, 2], [3, 4]]}


def test_query_numbers_must_be_ascii_digits(served):
    _, call = served
    for seed in ("\u0661\u0662", "\u00b2", "\uff11\uff12", "12\u0663", "-1", "1e3", " 12", "NaN", "9" * 50, ""):
        refused(call("GET", "/api/scene", {"method": "video", "seed": seed}), 400, "in ASCII digits")
    refused(call("GET", "/api/scene", {"method": "telepathy", "seed": "1"}), 400, "unknown method")
    refused(call("GET", "/api/scene", {"method": "video", "seed": "1000001"}), 400, "from 0 to 1000000")
    assert query_int({"seed": "12"}, "seed", 0) == 12 and query_int({}, "seed", 7) == 7
    assert int("\u0661\u0662") == 12  # what Python's int() would have let through


def test_oversized_bodies_are_refused_from_content_length_and_while_reading(served):
    server, call = served
    size = MAX_JSON_BYTES + 1
    answer = call("POST", "/api/run", body=b" " * size)
    refused(answer, 413, "the limit is 64 KB")
    assert answer[2] == 0  # refused from the header: nothing read
    chunks = [b" " * 16384] * 100  # no Content-Length (chunked): 1.6 MB
    answer = call("POST", "/api/run", chunks=chunks)
    refused(answer, 413, "over the 64 KB limit")
    assert answer[2] <= 5  # stopped once over the limit
    answer = call("POST", "/api/goal-image", chunks=[b"\x89PNG\r\n\x1a\n" + bytes(2**20)] * 3,
                  headers={"content-type": "image/png"})
    refused(answer, 413, "over the 2 MB limit")
    assert answer[2] == 2  # 2 MB + 16 bytes: the third part is never read
    refused(call("POST", "/api/goal-image", body=bytes(MAX_UPLOAD_BYTES + 1), headers={"content-type": "image/png"}),
            413, "the limit is 2 MB")
    assert not server.runs


def test_a_huge_image_is_refused_from_its_header_in_under_a_second(served):
    import time

    _, call = served
    for n in (12_000, 20_000):  # 12000x12000 is under PIL's own bomb limit: decoded, ~7 s and 0.4 GB here
        data = big_png(n, n)
        assert len(data) < MAX_UPLOAD_BYTES
        start = time.perf_counter()
        refused(call("POST", "/api/goal-image", body=data, headers={"content-type": "image/png"}), 400,
                "pixel limit")
        assert time.perf_counter() - start < 1.0
    start = time.perf_counter()  # under the pixel limit, over the camera's size: refused before decoding too
    refused(call("POST", "/api/goal-image", body=big_png(4000, 4000), headers={"content-type": "image/png"}), 400,
            "got 4000x4000")
    assert time.perf_counter() - start < 1.0


def test_uploads_of_the_wrong_size_or_kind_are_refused_and_the_right_one_is_kept(served):
    server, call = served
    png = {"content-type": "image/png"}
    refused(call("POST", "/api/goal-image", body=png_bytes(np.zeros((32, 48, 3), np.uint8)), headers=png), 400,
            "must be a 64x64 RGB image of the camera's view, got 32x48")
    refused(call("POST", "/api/goal-image", body=png_bytes(np.zeros((64, 64), np.uint8)), headers=png), 400,
            "8-bit RGB image, got mode L")
    refused(call("POST", "/api/goal-image", body=b"GIF89a" + bytes(64), headers={"content-type": "image/gif"}),
            400, "must be a PNG or JPEG")
    image = np.random.default_rng(0).integers(0, 255, (64, 64, 4), np.uint8)
    code, body, _ = call("POST", "/api/goal-image", body=png_bytes(image), headers=png)
    assert code == 200 and np.array_equal(server.uploads[body["id"]], image[..., :3])


def test_the_cli_and_the_page_refuse_the_same_mismatched_goal_image_by_the_same_rule(served, tmp_path,
                                                                                     monkeypatch, capsys):
    import typer

    from vismpc.api import plan_clicked_task
    from vismpc.cli import _read_goal_folder, _read_rgb, main
    from vismpc.image_input import size_message

    _, call = served
    rule = size_message("", (64, 64), (32, 48)).strip()  # "must be a 64x64 ... got 32x48 (...)"
    small = tmp_path / "small.png"
    small.write_bytes(png_bytes(np.zeros((32, 48, 3), np.uint8)))
    page = refused(call("POST", "/api/goal-image", body=small.read_bytes(), headers={"content-type": "image/png"}),
                   400, rule)
    monkeypatch.setattr(sys, "argv", ["vismpc", "plan", "--goal-image", str(small)])
    with pytest.raises(SystemExit) as exit_:
        main()
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert exit_.value.code != 0 and rule in err and "Traceback" not in err, err
    assert page == "the goal image " + rule
    folder = tmp_path / "goals"
    folder.mkdir()
    (folder / "a.png").write_bytes(small.read_bytes())
    with pytest.raises(typer.BadParameter, match="got 32x48"):
        _read_goal_folder(folder, (64, 64))
    with pytest.raises(ConfigError, match="got 32x48"):  # the Python API, before any model is loaded
        plan_clicked_task(tmp_path / "no-model", (30, 40), (24, 44), tmp_path / "p.gif",
                          goal_image=np.zeros((32, 48, 3), np.uint8))
    good = tmp_path / "good.png"  # and both accept the camera's size
    good.write_bytes(png_bytes(np.full((64, 64, 3), 7, np.uint8)))
    assert _read_rgb(good, "--goal-image", (64, 64)).shape == (64, 64, 3)
    assert call("POST", "/api/goal-image", body=good.read_bytes(), headers={"content-type": "image/png"})[0] == 200
