"""Appearance presets of the phantom, layered under the user's ``--config`` and ``--set``.

* ``textured``: the original look (rich multi-scale mucosa texture, no highlights or blur); the
  dataclass defaults of :class:`~pipeline.phantom.config.PhantomConfig`.
* ``realistic``: calibrated against the shared real sinus frames with
  ``scripts/phantom_realism.py`` (keypoint density, gradients, spectrum slope, highlights, blur,
  inlier matches per pair; see ``benchmarks/phantom_realism.md``): smooth mucosa with faint
  blotches and sparse vessels, wet highlights that move with the tip light, motion blur, optical
  blur and H.264 compression like an endoscope recorder.

``configs/phantom-realistic.yaml`` holds the same values (a test checks that they agree).
"""

from __future__ import annotations

import copy

APPEARANCE_PRESETS: dict[str, dict] = {
    "textured": {},
    "realistic": {
        "texture": {
            "blotch_strength": 1.0,
            "blotch_scale_mm": 8.0,
            "detail_strength": 0.10,
            "speckle_strength": 0.0,
            "vessel_strength": 0.2,
            "vessel_sparsity": 0.6,
            "bump_strength": 0.45,
            "bump_scale_mm": 1.1,
        },
        "endoscope": {
            "specular": 0.1,
            "wet_specular": 10.0,
            "wet_shininess": 120.0,
            "motion_blur": 0.25,
            "optical_blur_px": 0.0,
            "sharpen": 1.8,
            "noise_sigma": 0.012,
            "video_crf": 17,
        },
    },
}


def appearance_preset(name: str) -> dict:
    """``{"phantom": {...}}`` overrides of the appearance preset ``name`` (a copy)."""
    from pipeline.errors import ConfigError

    if name not in APPEARANCE_PRESETS:
        raise ConfigError(f"appearance {name!r} unknown; use one of {', '.join(APPEARANCE_PRESETS)}")
    return {"phantom": copy.deepcopy(APPEARANCE_PRESETS[name])}
