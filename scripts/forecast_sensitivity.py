"""How a trained run's held-out dynamic AP moves when its forecast is nudged at inference time.

    .venv/bin/python scripts/forecast_sensitivity.py RUN LOG [--sessions ID ...] [--frames 100]
        [--spread -1 1 2] [--flow-scale 0.8 1.2] [--fade-scale 2 4] [--keep -1] [--checkpoint last]
        [--weights auto]

Each variant runs the run's own network on the same evenly spaced frames, with one change to the propagation:
`--spread D` adds D to the bias of the learnt spread rate (more or less blur per step), `--flow-scale S` multiplies
the motion field by S (faster or slower transport, and the speed-tied fade with it), `--fade-scale K` multiplies
the speed-tied fade's learnt rate lambda by K (walkers' present let go sooner), `--keep D` adds D to the bias of the
learnt keep rate (less of every present kept). A variant that scores well
above the unchanged network points at what training got wrong: under-spread forecasts, or a field that is too fast
or too slow for the horizons it serves.
"""

from __future__ import annotations

import argparse
from contextlib import contextmanager

import numpy as np
import torch
import torch.nn.functional as F

import sogm.model.propagation as propagation


@contextmanager
def nudged(spread: float = 0.0, flow_scale: float = 1.0, keep: float = 0.0):
    """The propagation with its spread and keep biases offset and its field scaled (module globals, restored on
    exit)."""
    bias, keep_bias, flow_cells = propagation.SPREAD_BIAS, propagation.KEEP_BIAS, propagation.flow_cells
    propagation.SPREAD_BIAS, propagation.KEEP_BIAS = bias + spread, keep_bias + keep
    propagation.flow_cells = lambda raw: flow_scale * flow_cells(raw)
    try:
        yield
    finally:
        propagation.SPREAD_BIAS, propagation.KEEP_BIAS, propagation.flow_cells = bias, keep_bias, flow_cells


class NudgedModel:
    """A run as an evaluation method, predicting under `nudged(**change)`."""

    def __init__(self, run: str, checkpoint: str, weights: str, fade_scale: float = 1.0, **change):
        from sogm.evaluation.evaluate import ModelMethod

        self.method = ModelMethod(run, device="cpu", checkpoint=checkpoint, weights=weights)
        self.change = change
        if fade_scale != 1.0:  # lambda = softplus(raw): set raw so that lambda is scaled (this model's own copy)
            raw = self.method.predictor.model.propagation.speed_fade
            if raw is None:
                raise SystemExit(f"{run}: its propagation has no speed-tied fade (net2d.keep_by_speed off)")
            with torch.no_grad():
                raw.copy_(torch.log(torch.expm1(fade_scale * F.softplus(raw))))

    def __call__(self, samples):
        with nudged(**self.change):
            return self.method(samples)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("log")
    ap.add_argument("--sessions", nargs="*", default=None)
    ap.add_argument("--frames", type=int, default=100, help="evenly spaced frames of the chosen sessions")
    ap.add_argument("--spread", type=float, nargs="*", default=[-1.0, 1.0, 2.0])
    ap.add_argument("--flow-scale", type=float, nargs="*", default=[0.8, 1.2])
    ap.add_argument("--fade-scale", type=float, nargs="*", default=[])
    ap.add_argument("--keep", type=float, nargs="*", default=[])
    ap.add_argument("--checkpoint", default="last", choices=("best", "last"))
    ap.add_argument("--weights", default="auto", choices=("auto", "ema", "live"))
    args = ap.parse_args()
    from sogm.evaluation.evaluate import evaluate, held_out_dataset

    kw = dict(checkpoint=args.checkpoint, weights=args.weights)
    methods = {"unchanged": NudgedModel(args.run, **kw)}
    methods |= {f"spread {d:+g}": NudgedModel(args.run, spread=d, **kw) for d in args.spread}
    methods |= {f"flow x{s:g}": NudgedModel(args.run, flow_scale=s, **kw) for s in args.flow_scale}
    methods |= {f"fade x{k:g}": NudgedModel(args.run, fade_scale=k, **kw) for k in args.fade_scale}
    methods |= {f"keep {d:+g}": NudgedModel(args.run, keep=d, **kw) for d in args.keep}
    predictor = methods["unchanged"].method.predictor
    dataset, _, _ = held_out_dataset([args.log], args.sessions, predictor.config.grid,
                                     predictor.config.backbone.first_dl)
    picks = np.linspace(0, len(dataset) - 1, min(args.frames, len(dataset))).round().astype(int).tolist()
    results = evaluate(methods, dataset, indices=picks)["methods"]
    print(f"dynamic AP on {len(picks)} frames of {args.log}")
    print(f"{'variant':12s} " + " ".join(f"{k:>6s}" for k in ("1s", "2s", "3s", "4s", "mean")))
    for name, r in results.items():
        s = r["dynamic"]["summary"]["ap"]
        print(f"{name:12s} " + " ".join(f"{s[k]:6.3f}" for k in ("1s", "2s", "3s", "4s", "mean")))


if __name__ == "__main__":
    main()
