"""How a trained run's held-out dynamic AP moves when its forecast is nudged at inference time.

    .venv/bin/python scripts/forecast_sensitivity.py RUN LOG [--sessions ID ...] [--frames 100]
        [--spread -1 1 2] [--flow-scale 0.8 1.2] [--checkpoint last] [--weights auto]

Each variant runs the run's own network on the same evenly spaced frames, with one change to the propagation:
`--spread D` adds D to the bias of the learnt spread rate (more or less blur per step), `--flow-scale S` multiplies
the motion field by S (faster or slower transport, and the speed-tied fade with it). A variant that scores well
above the unchanged network points at what training got wrong: under-spread forecasts, or a field that is too fast
or too slow for the horizons it serves.
"""

from __future__ import annotations

import argparse
from contextlib import contextmanager

import numpy as np

import sogm.unet2d.propagation as propagation


@contextmanager
def nudged(spread: float = 0.0, flow_scale: float = 1.0):
    """The propagation with its spread bias offset and its field scaled (module globals, restored on exit)."""
    bias, flow_cells = propagation.SPREAD_BIAS, propagation.flow_cells
    propagation.SPREAD_BIAS = bias + spread
    propagation.flow_cells = lambda raw: flow_scale * flow_cells(raw)
    try:
        yield
    finally:
        propagation.SPREAD_BIAS, propagation.flow_cells = bias, flow_cells


class NudgedModel:
    """A run as an evaluation method, predicting under `nudged(**change)`."""

    def __init__(self, run: str, checkpoint: str, weights: str, **change):
        from sogm.evaluate import ModelMethod

        self.method = ModelMethod(run, device="cpu", checkpoint=checkpoint, weights=weights)
        self.change = change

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
    ap.add_argument("--checkpoint", default="last", choices=("best", "last"))
    ap.add_argument("--weights", default="auto", choices=("auto", "ema", "live"))
    args = ap.parse_args()
    from sogm.evaluate import evaluate, held_out_dataset

    kw = dict(checkpoint=args.checkpoint, weights=args.weights)
    methods = {"unchanged": NudgedModel(args.run, **kw)}
    methods |= {f"spread {d:+g}": NudgedModel(args.run, spread=d, **kw) for d in args.spread}
    methods |= {f"flow x{s:g}": NudgedModel(args.run, flow_scale=s, **kw) for s in args.flow_scale}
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
