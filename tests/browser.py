"""Open an HTML page in headless Chromium, driven by its own command line (no Python package):
what the page logged to the console, each image as the browser decoded it, and a screenshot."""
import html
import json
import pathlib
import re
import shutil
import subprocess

NAMES = ("chromium", "chromium-headless-shell", "chromium-browser", "google-chrome")
FLAGS = ("--headless", "--disable-gpu", "--no-sandbox", "--hide-scrollbars", "--no-first-run",
         "--virtual-time-budget=10000")
CHECK_ID = "browser-check"
# at the load event: each image drawn into a canvas (drawImage throws on one the browser could not
# decode) and its pixels read back, the page's height and its tables, written into the DOM for
# --dump-dom (which dumps once the load event's handlers have run)
CHECK = """<script>addEventListener("load", () => {
  const images = [...document.images].map((img) => {
    let drawn = false;
    try {
      const canvas = document.createElement("canvas");
      canvas.width = img.naturalWidth;
      canvas.height = img.naturalHeight;
      const context = canvas.getContext("2d");
      context.drawImage(img, 0, 0);
      const pixels = context.getImageData(0, 0, canvas.width, canvas.height).data;
      drawn = pixels.some((v, i) => i % 4 === 3 && v > 0);
    } catch (e) {}
    return {alt: img.alt, src: img.src.slice(0, 22), width: img.naturalWidth, height: img.naturalHeight, drawn};
  });
  const out = document.createElement("pre");
  out.id = "CHECK_ID";
  out.textContent = JSON.stringify({images, height: document.documentElement.scrollHeight,
    tables: [...document.querySelectorAll("table caption")].map((c) => c.textContent)});
  document.body.append(out);
});</script>""".replace("CHECK_ID", CHECK_ID)


def chromium() -> str | None:
    """The first Chromium binary of NAMES on PATH, or None."""
    return next((path for path in map(shutil.which, NAMES) if path), None)


def _run(exe: str, profile: pathlib.Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([exe, *FLAGS, f"--user-data-dir={profile}", *args], capture_output=True, text=True,
                          timeout=120, check=True)


def open_page(exe: str, page: pathlib.Path, folder: pathlib.Path, width: int = 1280) -> dict:
    """Load `page` (file://) twice: once as it is, logging the console to stderr and saving a
    screenshot of the whole page to folder/screenshot.png; once as a copy in `folder` with CHECK
    run at load. Returns {'console': console lines, 'images': [{alt, src (its start), width,
    height, drawn (decoded, with a visible pixel)}], 'tables': table captions, 'height': page height, 'screenshot': path}."""
    checked = folder / "checked.html"
    checked.write_text(page.read_text(encoding="utf-8").replace("<head>", "<head>" + CHECK, 1), encoding="utf-8")
    # the same width in both runs: the images scale with it, and so does the page's height
    dom = _run(exe, folder / "profile", "--dump-dom", f"--window-size={width},1000", checked.as_uri()).stdout
    found = re.search(f'<pre id="{CHECK_ID}">(.*?)</pre>', dom, re.S)
    if found is None:
        raise AssertionError(f"the check did not run in {checked}: no #{CHECK_ID} in the dumped DOM")
    result = json.loads(html.unescape(found.group(1)))
    screenshot = folder / "screenshot.png"
    shown = _run(exe, folder / "profile", "--enable-logging=stderr", "--v=0", f"--screenshot={screenshot}",
                 f"--window-size={width},{min(result['height'], 16000)}", page.as_uri())
    console = [line for line in shown.stderr.splitlines() if "CONSOLE" in line]
    return {**result, "console": console, "screenshot": screenshot}
