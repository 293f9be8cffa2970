"""The main job's choice of training processes (the job itself runs end to end in .ci/run)."""

from __future__ import annotations

import json

import torch

from sogm.commands.demo import training_processes


def test_main_job_trains_data_parallel_on_a_cpu_and_resumes_with_the_count_it_started_with(tmp_path):
    fresh = tmp_path / "fresh"
    assert training_processes(fresh) == (2 if not torch.cuda.is_available() and torch.get_num_threads() >= 2 else 1)
    for started_with in (1, 2, 3):  # an exact resume needs the same processes, whatever this machine would pick
        (tmp_path / "run.json").write_text(json.dumps({"world_size": started_with}))
        assert training_processes(tmp_path) == started_with


def test_the_report_says_how_sure_the_models_lead_is(tmp_path):
    from sogm.commands.demo import _summary_markdown

    ap = {"dynamic": {"summary": {"ap": {"1s": 0.2, "2s": 0.1, "3s": 0.1, "4s": 0.1, "mean": 0.15}}}}
    check = {"baselines": ["static", "constant_velocity"], "ahead": 30, "steps": 31, "surely_ahead_s": [1.0] * 12,
             "surely_behind_s": [], "interval": {"level": 0.95, "block_s": 4.0, "blocks": 19}}
    (tmp_path / "metrics.json").write_text(json.dumps({"methods": {"model": ap}, "model_vs_baselines": check}))
    split = {"train": ["s00_map", "s01_run"], "validation": "s02_run", "test": "s03_run"}
    text = _summary_markdown(tmp_path, split)
    assert "calibrated on s02_run" in text and "scored on s03_run" in text  # selected on one session, scored on another
    assert "| model | 0.200 | 0.100 | 0.100 | 0.100 | 0.150 |" in text
    assert ("ahead of static and constant_velocity at 30 of the 31 steps from 1 to 4 s. Its lead is sure (95 % "
            "interval above zero, 19 blocks of 4 s) at 12 of them, and its deficit at 0.") in text
    check["interval"]["blocks"] = 3  # a short held-out session
    (tmp_path / "metrics.json").write_text(json.dumps({"methods": {"model": ap}, "model_vs_baselines": check}))
    text = _summary_markdown(tmp_path, split)
    assert "31 steps from 1 to 4 s. Too few blocks of 4 s to say how sure (3, 10 needed)." in text
