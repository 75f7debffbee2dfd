"""SfM on a real sinus clip that SIFT alone splits (skips without ../shared/data).

``sinus-seq381-part1``: 64 in-vivo frames where the view turns fast; SIFT with the previous
defaults kept 47 keyframes and registered 35 of them in its largest model. The reference is the
original authors' SfM of the whole sequence (``motion.yaml``, not ground truth).
"""

from __future__ import annotations

import json

import numpy as np
import yaml

from pipeline.frames import FramesConfig
from pipeline.frames import run as frames
from pipeline.sfm import SfmConfig
from pipeline.sfm import run as sfm
from pipeline.sfm.reference import centre_error, load_reference_folder
from tests.conftest import shared_path


def test_real_clip_that_sift_splits_holds_together_in_one_model(tmp_path):
    data = shared_path("sinus-seq381-part1")
    f, cx, cy = (float(v) for v in (data / "camera_intrinsics_per_view").read_text(encoding="utf-8").split()[:3])
    calib = tmp_path / "calib.yaml"
    calib.write_text(yaml.safe_dump({"model": "PINHOLE", "width": 1920, "height": 1080, "fx": f, "fy": f,
                                     "cx": cx, "cy": cy, "dist": []}))
    fr = frames(FramesConfig(), source=data, intrinsics=calib, out_dir=tmp_path / "frames",
                mask=data / "undistorted_mask.bmp")
    assert len(fr.names) == 64  # every frame is needed for overlap: none thinned away
    res = sfm(SfmConfig(), frames_dir=tmp_path / "frames", out_dir=tmp_path / "sfm")
    summary = json.loads(res.summary_path.read_text(encoding="utf-8"))
    assert summary["matching"]["used"] == "sift+flow"  # ~3 SIFT features per 1000 valid px: flow tracks added
    assert res.registered >= 62, summary["model_sizes"]  # measured: 64 of 64 in one model
    assert summary["mean_track_length"] >= 5.0  # flow tracks span many frames (SIFT alone: ~7.7 on 48 frames)
    cams = json.loads(res.cameras_path.read_text(encoding="utf-8"))
    err = centre_error({im["name"]: np.array(im["center"]) for im in cams["images"]}, load_reference_folder(data))
    assert err["n"] == res.registered
    # measured 1.17 % of the path length with the final robust BA (1.24 without; the target 1 % is
    # not reached: the reference itself disagrees with the images where the error is largest, see docs/sfm.md)
    assert err["rms_pct"] < 1.25, err
