"""Pieces that several commands share: an argparse type and the end-of-run summary."""

from __future__ import annotations

import argparse
from typing import Callable


def size_arg(min_px: int, example: str) -> Callable[[str], tuple[int, int]]:
    """An argparse ``type`` for ``--size WxH``: ``(width, height)`` in pixels, each at least ``min_px``.

    ``example`` is the size the error message suggests (e.g. ``"320x256"``).
    """

    def _size(text: str) -> tuple[int, int]:
        try:
            w, h = (int(v) for v in text.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"--size {text!r}: use WxH, e.g. {example}") from None
        if w < min_px or h < min_px:
            raise argparse.ArgumentTypeError(f"--size {text!r}: width and height must be at least {min_px}")
        return w, h

    return _size


def summarise(result, log) -> None:
    """Log the short end-of-run summary: frames, points, scale, residuals, report path."""
    s = result.summaries
    lines = []
    fr, sf, de = s.get("frames") or {}, s.get("sfm") or {}, s.get("dense") or {}
    if sf:
        lines.append(f"frames: {sf.get('registered', '?')}/{sf.get('total', fr.get('selected', '?'))} registered")
        if len(sf.get("fragments") or []) > 1:
            lines.append(f"sfm fragments: {len(sf['fragments'])} of " + ", ".join(str(f["registered"]) for f in sf["fragments"])
                         + f" frames, {sf.get('registered_in_fragments', '?')} frames in all")
    if de:
        lines.append(f"dense points: {de.get('num_points', '?')}")
        if len(de.get("fragments") or []) > 1:
            lines.append("dense fragments: " + "; ".join(
                f"{f['id']}: {f['num_points']} points" if f.get("status") == "ok" else f"{f['id']}: FAILED ({f.get('reason')})"
                for f in de["fragments"]))
    tk = s.get("tracker") or {}
    if tk:
        trust = "trusted" if tk.get("trusted") else "NOT trusted: " + "; ".join(tk.get("problems", []))
        lines.append(f"tracker: {tk.get('keyframes_matched', '?')} keyframes, scale {tk.get('scale_mm_per_unit', float('nan')):.5g} "
                     f"mm/unit, residual {tk.get('residual_rms_mm', float('nan')):.3f} mm RMS ({trust})")
    rg = s.get("register") or {}
    if rg:
        ok = "ok" if rg.get("success") else "FAILED"
        lines.append(f"registration {ok}: scale {rg.get('scale', float('nan')):.4g}, rms {rg.get('rms_mm', float('nan')):.3f} mm, "
                     f"inliers {100 * rg.get('inlier_fraction', 0):.1f} %")
        frags = rg.get("fragments") or []
        if len(frags) > 1:  # each SfM fragment registered on its own (see docs/fragments.md)
            lines.append(f"fragments registered {sum(bool(f.get('success')) for f in frags)} of {len(frags)}: " + "; ".join(
                f"{f['id']} ({f.get('frames', '?')} frames) " + ("ok" if f.get("success") else f"FAILED ({f.get('failure_reason')})")
                for f in frags))
    rp = s.get("report") or {}
    for key in ("median_abs_mm", "p95_abs_mm"):
        if key in rp:
            lines.append(f"{key}: {rp[key]:.3f}")
    ev = s.get("evaluate") or {}
    for key in ("camera_centre_rms_mm", "median_abs_distance_to_truth_mm", "completeness"):
        if key in ev:
            lines.append(f"ground truth {key}: {ev[key]:.3f}")
    for name, sec in result.seconds.items():
        lines.append(f"{name}: {sec:.1f} s")
    for line in lines:
        log.info(line)
    log.info("report: %s", result.report_html)
