"""The report in a real browser: headless Chromium (Debian's `chromium`; .ci/run installs it)
loads index.html from the file system, and a probe added to a copy of the page lists every image
whose decode failed (complete with naturalWidth 0) and every image still loading; the page itself
is rendered to a PNG. Skipped where no Chromium is installed, except in CI."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import numpy as np
import pytest

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
if CHROMIUM is None and os.environ.get("CI") != "true":
    pytest.skip("no Chromium here (CI installs Debian's chromium)", allow_module_level=True)

PROBE = """<script>
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var broken = imgs.filter(function (i) { return i.complete && i.naturalWidth === 0; }).map(function (i) { return i.src; });
  var loading = imgs.filter(function (i) { return !i.complete; }).map(function (i) { return i.src; });
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-broken', broken.join(' '));
  document.body.setAttribute('data-loading', loading.join(' '));
  document.body.setAttribute('data-widths', imgs.map(function (i) { return i.naturalWidth; }).join(' '));
});
</script>"""


def chromium(*args, timeout=120):
    assert CHROMIUM is not None, "CI: chromium is not installed (.ci/run installs it)"
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--allow-file-access-from-files",
           "--virtual-time-budget=10000", "--hide-scrollbars", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)


def test_every_image_loads_in_chromium(reported, tmp_path):
    cap, _ = reported
    page = shutil.copytree(cap / "report", tmp_path / "report")
    html = (page / "index.html").read_text()
    n_img = len(re.findall(r"<img ", html))
    (page / "probe.html").write_text(html.replace("</body>", PROBE + "</body>"))
    proc = chromium("--dump-dom", (page / "probe.html").as_uri())
    assert proc.returncode == 0, proc.stderr[-2000:]
    body = re.search(r"<body([^>]*)>", proc.stdout)
    assert body, proc.stdout[:2000]
    attrs = dict(re.findall(r'data-(\w+)="([^"]*)"', body.group(1)))
    assert int(attrs["images"]) == n_img > 10
    assert attrs["broken"] == "" and attrs["loading"] == "", attrs
    assert all(int(w) > 0 for w in attrs["widths"].split())


def test_chromium_renders_the_page(reported, tmp_path):
    cap, _ = reported
    shot = tmp_path / "report.png"
    proc = chromium("--window-size=1280,2400", f"--screenshot={shot}", (cap / "report" / "index.html").as_uri())
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    from PIL import Image

    with Image.open(shot) as im:
        a = np.asarray(im.convert("RGB"), np.float64)
    assert a.shape[:2] == (2400, 1280)
    # not a blank page: text, tables and the figures put dark and coloured pixels on it
    assert (a.mean(axis=2) < 128).mean() > 0.01
    assert (np.ptp(a, axis=2) > 60).mean() > 0.005
