"""The weights that ship with the package (sogm/weights/small.pt): loadable without unpickling code, with their
provenance, and usable by `sogm run --weights small` before any training."""

from __future__ import annotations

import json

import numpy as np
import torch

from sogm.commands.run import install_weights
from sogm.data.log import Frame
from sogm.inference.network_tracks import NetworkTracks
from sogm.inference.predict import Predictor
from sogm.inference.shipped import SHIPPED_DIR, shipped_names, weights_path


def test_small_ships_as_plain_tensors_with_where_it_comes_from():
    assert "small" in shipped_names() and weights_path("small") == SHIPPED_DIR / "small.pt"
    ck = torch.load(weights_path("small"), map_location="cpu", weights_only=True)
    assert ck["config"]["preset"] == "small" and ck["global_step"] > 0
    about = ck["about"]
    assert "test split" in about["scored_on"] and "no simulator truth" in about["selected_on"]
    assert json.loads((SHIPPED_DIR / "small.json").read_text()) == about


def test_a_run_folder_from_the_shipped_weights_predicts(tmp_path):
    """A room's walls and a person walking across: the SOGM of the shipped weights has the run's grid."""
    info = install_weights("small", tmp_path / "run")
    assert info["weights_from"].endswith("small.pt")
    p = Predictor.from_run(tmp_path / "run")
    grid = p.config.grid
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 3000)
    walls = np.stack([6 * np.cos(a), 6 * np.sin(a), rng.uniform(-0.5, 1.5, 3000)], 1)
    frames, poses = [], []
    for k, step in enumerate(grid.window_steps):
        person = rng.normal([2.0 - 0.1 * step, 1.0, 0.3], [0.15, 0.15, 0.4], (200, 3))
        frames.append(Frame(100.0 - 0.1 * step, np.vstack([walls, person]).astype(np.float32)))
        poses.append(np.eye(4))
    # no labels here: the tracker it reads follows what its own 3D head sees (as a live robot's would)
    probs = p.predict_frames(frames, np.stack(poses), tracker=NetworkTracks())
    assert tuple(probs.shape) == (grid.n_steps, 3, grid.size, grid.size)
    assert torch.isfinite(probs).all() and float(probs.min()) >= 0 and float(probs.max()) <= 1
