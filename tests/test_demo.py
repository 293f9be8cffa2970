"""The main job's choice of training processes (the job itself runs end to end in .ci/run)."""

from __future__ import annotations

import json

import torch

from sogm.demo import training_processes


def test_main_job_trains_data_parallel_on_a_cpu_and_resumes_with_the_count_it_started_with(tmp_path):
    fresh = tmp_path / "fresh"
    assert training_processes(fresh) == (2 if not torch.cuda.is_available() and torch.get_num_threads() >= 2 else 1)
    for started_with in (1, 2, 3):  # an exact resume needs the same processes, whatever this machine would pick
        (tmp_path / "run.json").write_text(json.dumps({"world_size": started_with}))
        assert training_processes(tmp_path) == started_with
