"""report.html opens in headless Chromium and draws the 3-D view (WebGL) and the histogram.

Needs Debian's ``chromium`` package (``apt-get install -y chromium``); skipped when absent.
A control render with WebGL switched off must fail the 3-D check, so the check can fail.
"""

from __future__ import annotations

import shutil
import subprocess

import numpy as np
import pytest

from pipeline.report.html import HIST_BOX, VIEW3D_BOX

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
    "--hide-scrollbars", "--virtual-time-budget=20000", "--window-size=1200,900",
]


def _chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable"):
        exe = shutil.which(name)
        if exe:
            return exe
    pytest.skip("headless Chromium is not installed (Debian: apt-get install -y chromium)")


def screenshot(html, png, tmp_path, extra=()) -> np.ndarray:
    import matplotlib.image as mpimg

    cmd = [_chromium(), *CHROMIUM_FLAGS, *extra, f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={png}",
           html.resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180)
    assert png.is_file(), f"chromium wrote no screenshot (rc {proc.returncode}): {proc.stderr[-2000:]}"
    return mpimg.imread(png)[..., :3]


def drawn(img: np.ndarray, box, inset=(20, 60, 120, 60)) -> tuple[float, float]:
    """(fraction of pixels darker than 0.8 in some channel, intensity std) inside ``box`` (CSS px).

    ``inset`` (left, top, right, bottom) trims the modebar, buttons, colour bars (SVG, drawn even
    without WebGL) and the legend, leaving the area that only the plot itself fills.
    """
    s = img.shape[1] / 1200.0
    left, top, right, bottom = box
    left, top, right, bottom = left + inset[0], top + inset[1], right - inset[2], bottom - inset[3]
    x = img[int(top * s):int(bottom * s), int(left * s):int(right * s)]
    return float((x.min(axis=-1) < 0.8).mean()), float(x.std())


def _is_drawn(img, box, inset=(20, 60, 120, 60)) -> bool:
    dark, std = drawn(img, box, inset)
    return dark > 0.06 and std > 0.09


HIST_INSET = (50, 40, 0, 40)


def test_report_with_ct_renders_3d_view_and_histogram(report_ct, tmp_path):
    _, res = report_ct
    img = screenshot(res.report_html, tmp_path / "ct.png", tmp_path)
    assert _is_drawn(img, VIEW3D_BOX), f"3-D view blank: {drawn(img, VIEW3D_BOX)}"
    assert _is_drawn(img, HIST_BOX, HIST_INSET), f"histogram blank: {drawn(img, HIST_BOX, HIST_INSET)}"
    # control: the same page without WebGL shows plotly's 'WebGL is not supported' text only
    ctl = screenshot(res.report_html, tmp_path / "nogl.png", tmp_path, extra=["--disable-3d-apis"])
    assert not _is_drawn(ctl, VIEW3D_BOX), f"check cannot tell a failed 3-D view: {drawn(ctl, VIEW3D_BOX)}"
    assert _is_drawn(ctl, HIST_BOX, HIST_INSET)


def test_reconstruction_only_report_renders(report_noct, tmp_path):
    _, res = report_noct
    img = screenshot(res.report_html, tmp_path / "noct.png", tmp_path)
    assert _is_drawn(img, VIEW3D_BOX), f"3-D view blank: {drawn(img, VIEW3D_BOX)}"
    assert _is_drawn(img, HIST_BOX, HIST_INSET), f"histogram blank: {drawn(img, HIST_BOX, HIST_INSET)}"
