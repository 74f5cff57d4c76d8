"""Does the report's index.html fit the page? A screenshot and a layout measurement from headless
Chromium (issue 18: the recorder's accounting was wider than the page, which scrolled sideways).

    .venv/bin/python bench/report_screenshot.py out/formation_report [--shot /tmp/shot.png]

Writes the screenshot (default /tmp/shot.png) and prints the verdict: the page's scroll width
against the window's width, and every element whose right edge lies past the window. A
screenshot cannot show what is cut off, and `--dump-dom` alone is no layout, so a copy of the
page with a script that measures the laid-out page and writes the result into the DOM is
loaded and dumped. Exits 0 when nothing is wider than the page, 1 when something is, 2 without
Chromium (`apt-get install -y chromium`). A check to run by hand, not a test: CI has no browser.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

CHROMIUM = ("chromium", "chromium-browser", "google-chrome")
TIMEOUT_S = 120.0
MARK = "fiedler-layout-check"

# Runs after images have loaded (Chromium's virtual time budget lets them): the page's own
# width against the window's, and what sticks out past the window's right edge.
MEASURE = f"""
<script>
window.addEventListener("load", () => {{
  const w = window.innerWidth;
  const wide = [];
  for (const el of document.body.querySelectorAll("*")) {{
    const r = el.getBoundingClientRect();
    if (r.right > w + 0.5) {{
      wide.push({{tag: el.tagName.toLowerCase(), right: Math.round(r.right),
                 text: (el.textContent || el.getAttribute("src") || "").trim().slice(0, 60)}});
    }}
  }}
  const out = document.createElement("pre");
  out.id = "{MARK}";
  out.textContent = JSON.stringify({{
    scrollWidth: document.documentElement.scrollWidth, innerWidth: w,
    bodyWidth: Math.round(document.body.getBoundingClientRect().width),
    images: Array.from(document.images).map(i => [i.getAttribute("src"), i.naturalWidth,
                                                   Math.round(i.getBoundingClientRect().width)]),
    wide: wide.slice(0, 20)}});
  document.body.appendChild(out);
}});
</script>
"""


def chromium() -> str | None:
    for name in CHROMIUM:
        path = shutil.which(name)
        if path:
            return path
    return None


def browser_args(exe: str, profile: str, width: int, height: int) -> list[str]:
    args = [exe, "--headless", "--disable-gpu", "--disable-quic", "--no-first-run",
            "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--hide-scrollbars", f"--user-data-dir={profile}", f"--window-size={width},{height}"]
    if os.geteuid() == 0:  # Chromium refuses to run its sandbox as root
        args.insert(2, "--no-sandbox")
    return args


def screenshot(exe: str, index: Path, shot: Path, width: int, height: int) -> None:
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([*browser_args(exe, profile, width, height), f"--screenshot={shot}",
                        index.resolve().as_uri()],
                       check=True, capture_output=True, timeout=TIMEOUT_S)


def measure(exe: str, index: Path, width: int, height: int) -> dict:
    """Load a copy of the page (beside it, so its images resolve) with MEASURE added and read
    the measurement back from the dumped DOM."""
    page = index.read_text(encoding="utf-8").replace("</body>", MEASURE + "</body>")
    with tempfile.NamedTemporaryFile("w", suffix=".html", dir=index.parent, prefix=".layout-",
                                     delete=False, encoding="utf-8") as f:
        f.write(page)
        copy = Path(f.name)
    try:
        with tempfile.TemporaryDirectory() as profile:
            res = subprocess.run([*browser_args(exe, profile, width, height),
                                  "--run-all-compositor-stages-before-draw",
                                  "--virtual-time-budget=10000", "--dump-dom", copy.as_uri()],
                                 check=True, capture_output=True, text=True, timeout=TIMEOUT_S)
    finally:
        copy.unlink(missing_ok=True)
    m = re.search(rf'<pre id="{MARK}">(.*?)</pre>', res.stdout, re.S)
    if m is None:
        raise RuntimeError("the measuring script wrote nothing (did the page load?)")
    return json.loads(m.group(1).replace("&quot;", '"').replace("&lt;", "<")
                      .replace("&gt;", ">").replace("&amp;", "&"))


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path, help="the report folder or its index.html")
    ap.add_argument("--shot", type=Path, default=Path("/tmp/shot.png"))
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=2000)
    args = ap.parse_args()
    index = args.report / "index.html" if args.report.is_dir() else args.report
    if not index.is_file():
        print(f"{index}: no such file", file=sys.stderr)
        return 2
    exe = chromium()
    if exe is None:
        print("no Chromium: apt-get install -y chromium", file=sys.stderr)
        return 2
    screenshot(exe, index, args.shot, args.width, args.height)
    w, h = png_size(args.shot)
    print(f"screenshot: {args.shot} ({w} × {h} px) of {index}")
    m = measure(exe, index, args.width, args.height)
    print(f"window {m['innerWidth']} px; page scroll width {m['scrollWidth']} px; body "
          f"{m['bodyWidth']} px")
    for src, natural, shown in m["images"]:
        print(f"  image {src}: {natural} px wide, shown at {shown} px")
    fits = m["scrollWidth"] <= m["innerWidth"] and not m["wide"]
    for el in m["wide"]:
        print(f"  wider than the window: <{el['tag']}> right edge {el['right']} px: "
              f"{el['text']!r}")
    print("verdict: " + ("PASS, nothing is wider than the page" if fits else
                         "FAIL, the page scrolls sideways"))
    return 0 if fits else 1


if __name__ == "__main__":
    sys.exit(main())
