"""The hand-set and a learned cost of an SOGM side by side, as images for rerun (`sogm view --run RUN --cost FILE`).

Per SOGM, at a few times ahead (the learned cost's planner steps, 0.3 s apart; default 0.3, 1.2, 2.4, 3.6 s):
    <entity>/cost/handset/t<ms>   the nav2 costmap the hand-set planner reads (static max dynamic at that time):
                                  free black, risk orange, inscribed purple, lethal red
    <entity>/cost/learned/t<ms>   the learned cost of the state reached then, relative to a featureless state's,
                                  on a log scale from 1/20 (black) to 20 (yellow); blocked cells red
Both +y up, as sogm.viz.sogm_view's images.
"""

from __future__ import annotations

import numpy as np

from sogm.costmap.nav2 import INSCRIBED, LETHAL, MAX_NON_OBSTACLE, Nav2Costmap
from sogm.costmap.risk import RiskConfig, compute_risk
from sogm.learch.cost import LearnedCost, space_for

TIMES = (0.3, 1.2, 2.4, 3.6)
LOG_RANGE = np.log(20.0)  # the learned image spans exp(-LOG_RANGE) .. exp(LOG_RANGE) times a featureless state


def _ramp(v: np.ndarray) -> np.ndarray:
    """[0, 1] -> RGB float: black, red-orange, yellow."""
    v = np.clip(v, 0, 1)[..., None]
    return np.concatenate([255 * np.clip(1.6 * v, 0, 1), 220 * np.clip(1.6 * v - 0.6, 0, 1), 40 * v], -1)


def handset_images(sogm: np.ndarray, risk: RiskConfig | None = None, times=TIMES) -> dict[str, np.ndarray]:
    """{name: (H, W, 3) uint8} of the hand-set costmap at each time (the nearest SOGM layer)."""
    cm = Nav2Costmap.from_risk(compute_risk(np.asarray(sogm, np.float32), risk or RiskConfig()))
    combined = cm.combined()
    out = {}
    for t in times:
        k = min(int(round(t / cm.dt)), len(combined) - 1)
        c = combined[k]
        rgb = _ramp(c.astype(np.float32) / MAX_NON_OBSTACLE)
        rgb[c == INSCRIBED] = (150, 60, 200)
        rgb[c == LETHAL] = (255, 30, 30)
        out[f"t{int(round(t * 1000)):04d}"] = np.flipud(rgb).astype(np.uint8)
    return out


def learned_images(cost: LearnedCost, sogm: np.ndarray, dl: float = 0.12, times=TIMES) -> dict[str, np.ndarray]:
    """{name: (H, W, 3) uint8} of the learned cost over the whole grid at the planner step nearest each time."""
    sogm = np.asarray(sogm, np.float32)
    space = space_for(cost, sogm, dl, half=sogm.shape[-1] // 2)
    log_c = cost.log_cost(space.features)  # (K, H, W); a featureless state: 0
    out = {}
    for t in times:
        k = int(np.clip(round(t / cost.planner.dt) - 1, 0, len(log_c) - 1))
        rgb = _ramp((log_c[k] + LOG_RANGE) / (2 * LOG_RANGE))
        rgb[space.blocked] = (255, 30, 30)
        out[f"t{int(round(t * 1000)):04d}"] = np.flipud(rgb).astype(np.uint8)
    return out


def log_costs(rec, entity: str, sogm: np.ndarray, cost: LearnedCost, dl: float = 0.12, times=TIMES) -> int:
    """Log both costs of one SOGM under <entity>/cost/ at the recording's current time; -> images logged."""
    import rerun as rr

    n = 0
    for kind, images in (("handset", handset_images(sogm, cost.risk, times)),
                         ("learned", learned_images(cost, sogm, dl, times))):
        for name, img in images.items():
            rec.log(f"{entity}/cost/{kind}/{name}", rr.Image(img))
            n += 1
    return n
