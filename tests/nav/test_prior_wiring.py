"""The registration stage gets the tracker's prior and its tolerance (not the defaults)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.io_utils import write_json


def test_register_stage_gets_prior_and_tolerance(tmp_path, monkeypatch):
    import pipeline.register
    from pipeline.config import Config
    from pipeline.orchestrate import Inputs, _register
    from pipeline.runfolder import RunFolder

    rf = RunFolder(tmp_path / "run")
    tol = {"translation_mm": 7.5, "rotation_deg": 10.25, "scale_ratio": 1.03}
    prior = write_json(rf.stage_dir("tracker") / "prior.json", {"T_ct_from_cloud": np.eye(4), "tolerance": tol})
    seen = {}
    monkeypatch.setattr(pipeline.register, "run", lambda cfg, **kw: seen.update(cfg=cfg, **kw))
    cfg = Config()
    _register(cfg, Inputs(tracker=Path("poses.csv")), rf, tmp_path / "out")
    assert Path(seen["init"]) == prior
    c = seen["cfg"]
    assert (c.init_tolerance_mm, c.init_tolerance_deg, c.init_tolerance_scale) == (7.5, 10.25, 1.03)
    # without a tracker the registration runs as before: no prior, the configured tolerance
    _register(cfg, Inputs(), rf, tmp_path / "out")
    assert seen["init"] is None and seen["cfg"] == cfg.register
