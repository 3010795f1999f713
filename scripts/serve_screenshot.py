"""Draws docs/serve.png, the README's picture of `vismpc serve`: starts the page on a free port,
clicks the demo's designated pixel (30,40) and goal (24,44) in scene seed 5, runs the shipped SNA
with the page's default CEM (64 samples, 2 iterations, 6 MPC steps) and screenshots the page when the
episode has finished. Needs chromium (scripts/install_system_deps.sh) and the dev packages.

    .venv/bin/python scripts/serve_screenshot.py [--out docs/serve.png]
"""

import argparse
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from playwright.sync_api import sync_playwright

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "serve.png")
    parser.add_argument("--chromium", default="/usr/bin/chromium")
    args = parser.parse_args()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = subprocess.Popen([sys.executable, "-m", "vismpc", "serve", "--port", str(port), "--out",
                               str(ROOT / "runs" / "serve-screenshot"), "--device", "cpu"], cwd=ROOT)
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(240):
            try:
                urllib.request.urlopen(url + "/api/catalogue", timeout=1)
                break
            except OSError:
                time.sleep(0.25)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=args.chromium, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 1560, "height": 760})
            page.goto(url)
            page.wait_for_function("document.getElementById('camera-name').textContent.length > 0")
            for row, col in ((30, 40), (24, 44)):
                page.locator("#scene-canvas").click(position={"x": (col + 0.5) * 5, "y": (row + 0.5) * 5})
            page.click("#run")
            page.wait_for_selector("#downloads a", timeout=600_000)
            print(page.inner_text("#message"))
            args.out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(args.out), full_page=True)
            browser.close()
    finally:
        server.terminate()
        server.wait(10)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
