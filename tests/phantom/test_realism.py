"""Realistic appearance: the preset, wet highlights that move with the light, motion blur, and the
realism statistics (against known synthetic images and, when present, the shared real frames)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.conftest import shared_path
from tests.phantom.conftest import small_config


def _realistic(cfg):
    from pipeline.config import from_dict, merge, to_dict
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.presets import appearance_preset

    return from_dict(PhantomConfig, merge(to_dict(cfg), appearance_preset("realistic")["phantom"]))


def test_preset_yaml_matches_the_preset():
    from pathlib import Path

    from pipeline.config import load_config, read_yaml
    from pipeline.phantom.presets import appearance_preset

    yml = Path(__file__).resolve().parents[2] / "configs" / "phantom-realistic.yaml"
    assert read_yaml(yml) == appearance_preset("realistic")
    assert appearance_preset("textured") == {"phantom": {}}
    cfg = load_config(None, ["phantom.endoscope.video_crf=30"], base=appearance_preset("realistic"))
    assert cfg.phantom.endoscope.video_crf == 30  # --set wins over the preset
    assert cfg.phantom.endoscope.wet_specular > 0


def _renderer(cfg, airway):
    from pipeline.phantom.render import Renderer, camera_path, make_intrinsics
    from pipeline.phantom.texture import MucosaTexture

    intr = make_intrinsics(cfg.endoscope)
    poses = camera_path(airway, cfg.path, 6, cfg.seed)
    return Renderer(airway, intr, cfg.endoscope, MucosaTexture(cfg.texture, cfg.seed), cfg.seed), intr, poses


def _highlights(img: np.ndarray) -> np.ndarray:
    hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
    return (hsv[..., 2] >= 235) & (hsv[..., 1] <= 40)


def test_wet_highlights_move_with_the_light():
    """Highlights are not painted on the tissue: the wall points under the highlights of one view
    are mostly not highlights when seen from a pose 1 mm further (a texture would stay put)."""
    from pipeline.phantom.anatomy import make_airway
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.render import project_points

    cfg = _realistic(PhantomConfig(seed=0))
    cfg.endoscope.width, cfg.endoscope.height = 200, 160
    cfg.endoscope.noise_sigma = 0.0
    cfg.path.length_mm = 5.0
    r, intr, poses = _renderer(cfg, make_airway(cfg.airway, cfg.seed))
    moved, total = 0, 0
    for a, b in ((0, 1), (1, 2), (2, 3)):
        fa, fb = r.render(poses[a]), r.render(poses[b])
        spec_a, spec_b = _highlights(fa.image), _highlights(fb.image)
        v, u = np.nonzero(spec_a & fa.valid)
        if len(u) == 0:
            continue
        rays = np.linalg.inv(intr.K) @ np.stack([u, v, np.ones_like(u)]).astype(float)
        p_cam = (rays * fa.depth_mm[v, u]).T
        p_ct = p_cam @ poses[a][:3, :3].T + poses[a][:3, 3]
        Tb = np.linalg.inv(poses[b])
        q = p_ct @ Tb[:3, :3].T + Tb[:3, 3]
        uv = np.round(project_points(intr, q)).astype(int)
        ok = (q[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < fb.image.shape[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < fb.image.shape[0])
        # dilate B's highlights by 1 px so that a highlight that stays put counts as such
        spec_b = cv2.dilate(spec_b.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        still = spec_b[uv[ok, 1], uv[ok, 0]]
        moved += int((~still).sum())
        total += int(ok.sum())
    assert total > 20, "the realistic preset shows no highlights on the small airway"
    # (a highlight painted on the tissue would stay: ~0 moved, up to the 1 px dilation)
    assert moved / total > 0.3


def test_textured_has_no_white_highlights(small_airway):
    r, _, poses = _renderer(small_config(width=200, height=160), small_airway)
    assert _highlights(r.render(poses[2]).image).mean() < 1e-3


def test_motion_blur_smooths_along_the_motion(small_airway):
    cfg = small_config(width=200, height=160)
    cfg.endoscope.noise_sigma = 0.0
    cfg.endoscope.auto_exposure = False  # its smoothing over frames would differ between the renderers
    sharp, _, poses = _renderer(cfg, small_airway)
    import copy

    cfg = copy.deepcopy(cfg)  # the renderer keeps a reference to its config
    cfg.endoscope.motion_blur = 1.0
    blurred, _, _ = _renderer(cfg, small_airway)
    fa = sharp.render(poses[3], poses[2])
    a = fa.image
    b = blurred.render(poses[3], poses[2]).image
    c = blurred.render(poses[3]).image  # no previous pose: nothing to blur along
    np.testing.assert_array_equal(a, c)
    inner = cv2.erode(fa.valid.astype(np.uint8), np.ones((11, 11), np.uint8)) > 0  # not the rim of the view
    lap = lambda im: cv2.Laplacian(cv2.cvtColor(im, cv2.COLOR_RGB2GRAY).astype(np.float32), cv2.CV_32F)[inner].var()  # noqa: E731
    assert lap(b) < 0.8 * lap(a)


def test_psd_slope_recovers_a_power_law():
    from pipeline.phantom.realism import psd_slope

    rng = np.random.default_rng(0)
    n = 128
    f = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    f[0, 0] = 1.0
    for beta in (2.0, 3.0):  # power ~ f^-beta
        spec = (rng.standard_normal((n, n)) + 1j * rng.standard_normal((n, n))) * f ** (-beta / 2)
        img = np.real(np.fft.ifft2(spec))
        assert psd_slope(img) == pytest.approx(-beta, abs=0.3)


def test_frame_stats_on_known_blobs():
    from pipeline.phantom.realism import _psd_square, frame_stats

    img = np.full((120, 160, 3), (150, 60, 40), np.uint8)
    img[10:15, 10:15] = 255     # 25 px highlight
    img[50:52, 80:90] = 250     # 20 px highlight
    img[100, 100] = 255         # 1 px: below the frames stage's minimum blob area
    mask = np.ones((120, 160), bool)
    st = frame_stats(img, mask, _psd_square(mask))
    assert st["spec_fraction"] == pytest.approx(46 / mask.sum())
    assert sorted(st["blob_areas"]) == [20.0, 25.0]
    assert st["grad_median"] == 0.0


def test_realistic_phantom_statistics_near_real_frames(tmp_path, small_airway):
    """Regression check of the calibration on a few frames (the full measurement with SIFT and
    matching is ``scripts/phantom_realism.py``): the image statistics of a short realistic phantom
    lie within +-35 % of the real sinus frames (the benchmark meets +-25 % on 60 frames)."""
    from pipeline.config import from_dict, merge, to_dict
    from pipeline.phantom import run
    from pipeline.phantom.config import PhantomConfig
    from pipeline.phantom.realism import load_phantom, load_real, measure

    real = [measure(load_real(shared_path(n), max_frames=12), with_sfm=False) for n in ("sinus-seq35", "sinus-seq381-part1")]
    cfg = PhantomConfig(seed=0)
    cfg.write_ct = False
    cfg.endoscope.frames = 12
    cfg.path.length_mm = 6.0
    cfg = _realistic(cfg)
    out = tmp_path / "ph"
    run(cfg, out_dir=out)
    ph = measure(load_phantom(out), with_sfm=False)
    for k in ("grad_median", "grad_p90", "psd_slope", "blur_lapvar"):
        ref = np.mean([getattr(r, k) for r in real])
        assert abs(getattr(ph, k) / ref - 1) <= 0.35, (k, getattr(ph, k), ref)
