"""``bevad study`` (bevad/study.py): end to end at its smallest size, its seed summary and errors."""

import json

import pytest

from bevad.cli import main
from bevad.study import StudyConfig, StudyRun
from bevad.study_report import summarize_seeds


@pytest.mark.slow
def test_study_smoke_runs_every_stage_and_writes_the_report(tmp_path):
    out = tmp_path / "study"
    assert main(["study", "tiny", "--smoke", "--out", str(out)]) == 0
    results = json.loads((out / "results.json").read_text())
    rows = results["rows"]
    # Steps axis: both checkpoints of the largest data size; data axis: the last of each size;
    # the variant: its last checkpoint on the largest size.
    got = [(r["split"], r["variant"], r["step"]) for r in rows]
    assert got == [("scaling_3", "", 4), ("scaling_4", "", 2), ("scaling_4", "", 4),
                   ("scaling_4", "trajectory", 4)]  # fmt: skip
    assert rows[0]["episodes"] <= rows[-1]["episodes"]
    for r in rows:
        assert 0.0 <= r["PDMS"] <= 1.0 and 0.0 <= r["DS"] <= 100.0 and r["IR_s"] >= 0.0
        assert r["samples_per_s"] > 0.0
    refs = results["references"]
    assert refs["expert"]["PDMS"] > 0.5 and 0.0 <= refs["constant velocity"]["PDMS"] <= 1.0
    assert 0.0 <= refs["ego-status MLP"]["PDMS"] <= 1.0 and "DS" in refs["lane follower"]
    fits = refs["ego-status MLP"]["PDMS_fits"]
    assert len(fits) == 3 and refs["ego-status MLP"]["PDMS"] == pytest.approx(sum(fits) / 3)
    # The planner runs trained from the BEV cache of the study's own stage-1 perception, loading
    # only its perception and detection (tokenizer and planner start fresh).
    train_cfg = (out / "runs" / "point_scaling_4_seed0" / "config.yaml").read_text()
    assert "bev_cache: study_bev_pretrain_" in train_cfg and "freeze_bev: true" in train_cfg
    assert "- perception\n- detection" in train_cfg
    variant_cfg = (out / "runs" / "point_scaling_4_trajectory_seed0" / "config.yaml").read_text()
    assert "representation: entangled" in variant_cfg
    (cache,) = (out / "data" / "bev_cache").glob("study_bev_pretrain_*")
    assert (cache / "info.json").is_file() and f"bev_cache: {cache.name}" in train_cfg
    report = (out / "report.md").read_text()
    for name in ("pdms_vs_steps.png", "pdms_vs_data.png", "ds_vs_steps.png", "ds_vs_data.png"):
        assert (out / name).stat().st_size > 1000 and f"]({name})" in report
    # Rebuilding the report reads the stored evaluations, and nothing is evaluated again.
    stamps = {p: p.stat().st_mtime_ns for p in out.glob("runs/*/eval/*.json")}
    (out / "report.md").unlink()
    assert main(["study", "tiny", "--smoke", "--out", str(out), "--report-only"]) == 0
    assert "| point | trajectory | scaling_4 |" in (out / "report.md").read_text()
    assert stamps == {p: p.stat().st_mtime_ns for p in out.glob("runs/*/eval/*.json")}


def _row(seed, step, **metrics):
    return {"planner": "point", "split": "train_6", "variant": "", "seed": seed, "step": step,
            "episodes": 12, **metrics}  # fmt: skip


def test_the_seed_summary_averages_the_last_step_of_each_seed():
    rows = [_row(0, 500, DS=10.0, PDMS=0.5), _row(0, 1000, DS=30.0, PDMS=0.7),
            _row(1, 1000, DS=50.0, PDMS=0.8), _row(1, 500, DS=99.0, PDMS=0.1)]  # fmt: skip
    small = {**_row(0, 1000, PDMS=0.2), "split": "train_3", "episodes": 6}
    first, line = summarize_seeds([*rows, small])
    assert first["split"] == "train_3"  # ordered by data size, not by the split's name
    assert line["seeds"] == [0, 1] and line["step"] == 1000
    assert line["DS"] == pytest.approx(40.0) and line["PDMS"] == pytest.approx(0.75)
    assert line["values"]["DS"] == [(0, 30.0), (1, 50.0)] and "IR_s" not in line


def test_runs_are_every_planner_and_size_then_the_variants_for_each_seed():
    cfg = StudyConfig(planners=("point", "diffusion"), data_sizes=("train_3", "train_6"),
                      variants=("point:p1_full",), seeds=(0, 1))  # fmt: skip
    runs = cfg.study_runs()
    assert len(runs) == 10 and runs[4] == StudyRun("point", "train_6", "p1_full", 0)
    assert runs[4].name == "point_train_6_p1_full_seed0"
    assert [r.seed for r in runs] == [0] * 5 + [1] * 5
    assert StudyConfig(data_sizes=(1, 4)).data_sizes == ("scaling_1", "scaling_4")
    assert StudyConfig(seed=3).seeds == (3,)
    largest = StudyConfig(drive="largest", data_sizes=("train_3", "train_6"))
    assert not largest.drives(StudyRun("point", "train_3"))
    assert largest.drives(StudyRun("point", "train_6", "trajectory"))
    last = StudyConfig(drive="last", data_sizes=("train_3", "train_6"))
    assert last.drives(StudyRun("point", "train_3")) and last.drives(
        StudyRun("diffusion", "train_6")
    )
    assert not StudyConfig(drive="none").drives(StudyRun("point", "train_6"))


def test_a_variant_adds_its_overrides_to_the_planner_config(tmp_path):
    from bevad.study import _planner_config

    cfg = StudyConfig(variants=("diffusion:drive_off",), data_sizes=("train_6",))
    run = cfg.study_runs()[-1]
    assert run == StudyRun("diffusion", "train_6", "drive_off", 0)
    train = _planner_config(cfg, run, tmp_path / "data", tmp_path / "p", "c", 10, tmp_path / "o")
    assert train.data.drive_off_weight == 3.0 and train.data.split == "train_6"
    plain = _planner_config(cfg, cfg.study_runs()[0], tmp_path, tmp_path, "c", 10, tmp_path)
    assert plain.data.drive_off_weight == 1.0


def test_variants_compose_with_plus_and_keep_their_order(tmp_path):
    from bevad.study import _planner_config, variant_overrides

    assert variant_overrides("target_point_16+ego_off") == [
        "policy.planner.target_point=16",
        "policy.head.ego_status_at_inference=false",
    ]
    assert variant_overrides("") == []
    cfg = StudyConfig(variants=("point:target_point_16+ego_off",), data_sizes=("train_6",))
    run = cfg.study_runs()[-1]
    assert run.name == "point_train_6_target_point_16+ego_off_seed0"
    train = _planner_config(cfg, run, tmp_path / "data", tmp_path / "p", "c", 10, tmp_path / "o")
    assert train.policy.planner.target_point == 16
    assert train.policy.head.ego_status_at_inference is False
    with pytest.raises(ValueError, match=r"unknown variant 'ego_off\+p9' \(p9\)"):
        variant_overrides("ego_off+p9")


def test_controller_overrides_drive_the_planners_and_key_their_evaluations():
    plain = StudyConfig()
    assert plain.controller_config() is None and "controller" not in plain.eval_key()
    cfg = StudyConfig(controller=("brake_speed=0.2",))
    assert cfg.controller_config().brake_speed == 0.2
    # planner evaluations under another controller are not reused; the references are
    assert cfg.eval_key() == {**plain.eval_key(), "controller": ["brake_speed=0.2"]}
    assert cfg.reference_key() == plain.reference_key() == plain.eval_key()
    with pytest.raises(ValueError, match="brake_sped"):
        StudyConfig(controller=("brake_sped=0.2",))


def test_report_only_without_a_study_says_so(tmp_path, capsys):
    assert main(["study", "tiny", "--out", str(tmp_path), "--report-only"]) != 0
    assert f"no study under {tmp_path}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"planners": ("mlp",)}, "planner 'mlp'"),
        ({"variants": ("point:p9",)}, "variant 'point:p9'"),
        ({"variants": ("p1_full",)}, "variant 'p1_full'"),
        ({"variants": ("point:ego_off+p9",)}, r"variant 'point:ego_off\+p9'"),
        ({"variants": ("point:",)}, "variant 'point:'"),
        ({"data_sizes": ("scaling_7",)}, "data size 'scaling_7'"),
        ({"data_sizes": ("half",)}, "data size 'half'"),
        ({"drive": "some"}, "drive 'some'"),
        ({"stage1": "lanes"}, r"stage1 'lanes' \(detection, map\)"),
    ],
)
def test_bad_study_settings_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        StudyConfig(**kwargs)


def test_stage1_is_the_papers_detection_pretraining_or_bevad_m_with_the_map_head(tmp_path):
    from bevad.study import stage1_recipe
    from recipes.config import load_train_config

    for stage1, recipe, map_on in (("detection", "perception_pretrain", False),
                                   ("map", "bevad_m", True)):  # fmt: skip
        cfg = StudyConfig(stage1=stage1, perception_steps=300)
        name, overrides = stage1_recipe(cfg, tmp_path / "data", tmp_path / "run")
        assert name == recipe and "steps=300" in overrides and "tiny=true" in overrides
        train = load_train_config(name, overrides)  # every override is a known key
        assert train.steps == 300 and train.output_dir == str(tmp_path / "run")
        assert (train.policy.map is not None and train.policy.map.enabled) == map_on


def test_routes_come_from_the_worldbench_suite_or_the_held_out_maps():
    from bevad.study import _routes
    from bevad.suites.worldbench import worldbench_routes
    from bevad.world.routes import EVAL_MAPS

    suite = _routes(StudyConfig(route_suite="worldbench-v2", routes=3))
    assert suite == worldbench_routes("worldbench-v2")[:3]
    held = _routes(StudyConfig(routes=2))
    assert len(held) == 2 and all(r.map_id in EVAL_MAPS for r in held)


@pytest.mark.parametrize(
    "held, expected",
    [
        ({}, {"resume": False, "overwrite": False}),  # a new run
        (
            {"logs/train.csv": "step\n"},
            {"resume": False, "overwrite": True},
        ),  # killed before a save
        ({"checkpoints/last": "000400\n"}, {"resume": True, "overwrite": False}),  # killed later
        ({"checkpoints/last": "000800\n"}, None),  # done: not trained again
    ],
)
def test_a_stopped_run_is_resumed_or_restarted_and_a_finished_one_kept(
    tmp_path, monkeypatch, held, expected
):
    import recipes.train_il
    from bevad import study

    cfg = StudyConfig(out=tmp_path, batch_size=2, snippet_length=1)
    run = StudyRun("point", "train_3")
    out = tmp_path / "runs" / run.name
    for name, text in held.items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_text(text)
    calls = []
    monkeypatch.setattr(study, "_planner_config", lambda *a: "config")

    def fake_recipe(config, **kw):  # what the recipe leaves behind: its run directory
        out.mkdir(parents=True, exist_ok=True)
        calls.append(kw)

    monkeypatch.setattr(recipes.train_il, "recipe_main", fake_recipe)
    assert study._train(cfg, run, "data", "perception", "cache", steps=800) == out
    assert calls == ([expected] if expected else [])
    if expected:
        timing = json.loads((out / "train_time.json").read_text())
        assert timing["steps"] == (400 if expected["resume"] else 800)
        assert timing["frames"] == timing["steps"] * 2


def test_the_report_lists_the_stage_timings_and_every_reference(tmp_path):
    from bevad.study_report import write_report

    cfg = StudyConfig(out=tmp_path, data_sizes=("train_3",))
    results = {"rows": [], "steps": 800, "timings": {"training": 12.5, "evaluation": 3.25},
               "references": {"expert": {"PDMS": 0.872, "DS": 96.9}}}  # fmt: skip
    report = write_report(cfg, results).read_text()
    assert "| training | 12.5 |" in report and "| evaluation | 3.2 |" in report
    assert "| expert | 0.872 | 96.9 | - | - | - | - |" in report


def test_cache_names_tell_apart_perceptions_of_same_named_runs(tmp_path):
    from bevad.study import cache_name

    a = tmp_path / "a" / "train" / "checkpoints" / "001500" / "pretrained_model"
    b = tmp_path / "b" / "train" / "checkpoints" / "001500" / "pretrained_model"
    assert cache_name(a).startswith("study_train_001500_") and cache_name(a) != cache_name(b)
    assert cache_name(a) == cache_name(a.parent / ".." / "001500" / "pretrained_model")
    assert cache_name(tmp_path / "bev_pretrain").startswith("study_bev_pretrain_")
