"""``bevad study`` end to end at its smallest size (bevad/study.py)."""

import json

import pytest

from bevad.cli import main


@pytest.mark.slow
def test_study_smoke_runs_every_stage_and_writes_the_report(tmp_path):
    out = tmp_path / "study"
    assert main(["study", "tiny", "--smoke", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    rows = results["rows"]
    # Steps axis: both checkpoints of the largest data size; data axis: the last of each size.
    assert [(r["data_size"], r["step"]) for r in rows] == [(3, 4), (4, 2), (4, 4)]
    assert rows[0]["episodes"] <= rows[-1]["episodes"]
    for r in rows:
        assert 0.0 <= r["PDMS"] <= 1.0 and 0.0 <= r["DS"] <= 100.0
    refs = results["references"]
    assert refs["expert"]["PDMS"] > 0.5 and 0.0 <= refs["constant velocity"]["PDMS"] <= 1.0
    # The planner runs trained from the BEV cache of the study's own stage-1 perception.
    train_cfg = (out / "runs" / "point_scaling_4" / "config.yaml").read_text()
    assert "bev_cache: study_bev_pretrain" in train_cfg and "freeze_bev: true" in train_cfg
    assert (out / "data" / "bev_cache" / "study_bev_pretrain" / "info.json").is_file()
    report = (out / "report.md").read_text()
    for name in ("pdms_vs_steps.png", "pdms_vs_data.png", "ds_vs_steps.png", "ds_vs_data.png"):
        assert (out / name).stat().st_size > 1000 and f"]({name})" in report
