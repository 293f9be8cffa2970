"""Dynamic LEARCH (Silver, Bagnell, Stentz): learn a per-state cost from demonstrations, one timestep at a time.

Every timestep t of every demonstration is one example (`prepare`): the states visible at t with their features
(cached once: they do not change while the cost does), the demonstrator's state at t and its remainder at the
planner's steps t + k dt, and a terminal cost beyond the horizon. Each iteration (`learn`):

    C         = dt * exp(log C(f)) on visible states, dt * alternate_cost elsewhere
    plan      = the planner's optimum on C from the demonstrator's state at t (loss-augmented: C * exp(-margin)
                at states farther than `tolerance` from the demonstration), to its goal through the terminal
    example   = the demonstrated remainder, or (corridor) the optimum on C among paths within `corridor` m of it
    visits    U+: the example's visible states (the gradient is positive there: regression target -1),
              U-: the plan's (target +1); a step where both are within `tolerance` of each other cancels
    R         = the projection of those targets: weighted least squares over the features (balanced: positives and
                negatives carry equal total weight), or a regression tree
    log C    += eta_i * R          (C <- C * exp(eta_i R): it stays positive)

The training loss reported per iteration is the margin loss of the paper's figures: the share of visible
demonstrated states that the plan on the current cost (not loss-augmented) does not reproduce within `tolerance`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from tqdm import tqdm

from sogm.core.errors import SogmError
from sogm.learch.config import LearchConfig
from sogm.learch.cost import LearnedCost, Tree
from sogm.learch.demos import Demonstration
from sogm.learch.features import StateSpace, state_space
from sogm.learch.planner import StateCostPlanner, local_terminal, path_cost
from sogm.planning.spatiotemporal import BLOCKED_COST
from sogm.tracking.perception import world_to_robot


@dataclass
class Example:
    """One timestep of one demonstration, ready to plan: its lattice, terminal (h, w) m, and the demonstration's
    states at the planner's steps k = 0 .. K: lattice cells (K+1, 2) (clipped onto it), `inside` (K+1,) where
    they lie on it, xy (K+1, 2) m in the robot frame at t; far (K, h, w) states farther than the tolerance."""

    demo: int
    index: int
    space: StateSpace
    terminal: np.ndarray
    cells: np.ndarray
    inside: np.ndarray
    xy: np.ndarray
    far: np.ndarray
    flag: bool = False
    # a synthetic expert's own plan at t against its remainder: mean distance (m) over the steps (nan without one);
    # what makes a timestep inconsistent (the plan is not what it then did), for evaluation only
    gap: float = float("nan")

    def visible_at(self, cells: np.ndarray, inside: np.ndarray) -> np.ndarray:
        """(K,) whether a path's states (cells (K+1, 2)) at steps 1 .. K are visible."""
        k = np.arange(len(cells) - 1)
        return inside[1:] & self.space.visible[k, cells[1:, 0], cells[1:, 1]]


def _example(demo: Demonstration, d: int, n: int, cfg: LearchConfig) -> Example | None:
    """Timestep n of demo d as an Example; None when too little of the demonstration is left."""
    p = cfg.planner
    t0 = demo.stamps[n]
    times, _ = demo.trajectory()
    pose = demo.poses[n]
    if times[-1] - t0 < cfg.min_remaining - 1e-9 or np.hypot(*(demo.goal - pose[:2])) < cfg.tolerance:
        return None
    valid = None if demo.valid is None else demo.valid[n]
    space = state_space(demo.sogm_at(n), cfg.features, p, cfg.risk, demo.dl, valid, cfg.visible_range,
                        cfg.person_threshold, cfg.distance_cap)
    xy = world_to_robot(demo.positions(t0 + np.arange(p.n_steps + 1) * p.dt), pose)
    h = space.half
    raw = np.rint(xy[:, ::-1] / demo.dl).astype(int) + h
    inside = (raw >= 0).all(1) & (raw <= 2 * h).all(1)
    if demo.terminal is not None:
        terminal = space.crop(demo.terminal[n]).astype(np.float32)
    else:
        terminal = local_terminal(space.static, space.blocked, world_to_robot(demo.goal[None], pose)[0], demo.dl,
                                  p.w_static)
    ax = (np.arange(2 * h + 1) - h) * demo.dl
    far = np.hypot(ax[None, None, :] - xy[1:, 0, None, None], ax[None, :, None] - xy[1:, 1, None, None])
    flag = bool(demo.flags[n]) if demo.flags is not None else False
    gap = float("nan")
    if demo.expert_plans is not None:
        plan = world_to_robot(demo.expert_plans[n], pose)
        gap = float(np.hypot(*(plan[1:] - xy[1:len(plan)]).T).mean())
    return Example(d, n, space, terminal, np.clip(raw, 0, 2 * h), inside, xy, far > cfg.tolerance, flag, gap)


def prepare(demos: list[Demonstration], cfg: LearchConfig, progress: bool = True, desc: str = "features"):
    """Every usable timestep of every demonstration as an Example (features computed once, here)."""
    todo = [(d, n) for d, demo in enumerate(demos) for n in range(len(demo))]
    out = []
    for d, n in tqdm(todo, desc=desc, unit="timestep", disable=not progress, leave=False):
        ex = _example(demos[d], d, n, cfg)
        if ex is not None and ex.visible_at(ex.cells, ex.inside).any():
            out.append(ex)
    if not out:
        raise SogmError("no usable timestep in the demonstrations (too short, or never visible)")
    return out


# ---- one pass over the examples -----------------------------------------------------------------
def _costs(model: LearnedCost, ex: Example, cfg: LearchConfig) -> np.ndarray:
    return model.state_cost(ex.space, cfg.alternate_cost)


def misses(ex: Example, plan_xy: np.ndarray, cfg: LearchConfig) -> tuple[int, int]:
    """(demonstrated visible states the plan misses by more than the tolerance, demonstrated visible states)."""
    vis = ex.visible_at(ex.cells, ex.inside)
    off = np.hypot(*(plan_xy[1:] - ex.xy[1:]).T) > cfg.tolerance
    return int((off & vis).sum()), int(vis.sum())


def corridor_example(planner: StateCostPlanner, cost: np.ndarray, ex: Example, width: float):
    """The cheapest path on `cost` whose visible states stay within `width` m of the demonstration's (or in its
    cell) -> (cells, inside, xy); the demonstration itself where no such path exists."""
    k = np.arange(len(ex.cells) - 1)
    own = np.zeros(ex.far.shape, bool)
    own[k, ex.cells[1:, 0], ex.cells[1:, 1]] = ex.inside[1:]
    ax = (np.arange(ex.far.shape[-1]) - ex.space.half) * planner.dl
    dist = np.hypot(ax[None, None, :] - ex.xy[1:, 0, None, None], ax[None, :, None] - ex.xy[1:, 1, None, None])
    constrained = ex.visible_at(ex.cells, ex.inside)[:, None, None]
    outside = constrained & ~((dist <= width) | own)
    path = planner.plan_states(cost + BLOCKED_COST * outside, ex.terminal, ex.space.blocked)
    if not path.cost < BLOCKED_COST / 2:
        return ex.cells, ex.inside, ex.xy
    return path.cells, np.ones(len(path.cells), bool), path.xy


def visit_rows(ex: Example, plan, example, tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Regression rows of one example: features (n, F) and targets (n,) (-1 at the example's visible states,
    +1 at the plan's), the steps where both agree within the tolerance left out."""
    cells, inside, xy = example
    pcells, pinside = plan.cells, np.ones(len(plan.cells), bool)
    e_vis, p_vis = ex.visible_at(cells, inside), ex.visible_at(pcells, pinside)
    agree = e_vis & p_vis & (np.hypot(*(plan.xy[1:] - xy[1:]).T) <= tolerance)
    k = np.arange(len(cells) - 1)
    e, p = e_vis & ~agree, p_vis & ~agree
    f = ex.space.features
    rows = np.concatenate([f[k[e], cells[1:][e, 0], cells[1:][e, 1]], f[k[p], pcells[1:][p, 0], pcells[1:][p, 1]]])
    return rows, np.concatenate([-np.ones(e.sum()), np.ones(p.sum())])


@dataclass
class Pass:
    """What one pass over the examples gives: regression rows, the margin loss and the slack per example."""

    rows: np.ndarray
    targets: np.ndarray
    missed: int
    visible: int
    slack: np.ndarray

    @property
    def loss(self) -> float:
        return self.missed / max(self.visible, 1)


def gradient_pass(planner: StateCostPlanner, model: LearnedCost, examples: list[Example], cfg: LearchConfig,
                  want_rows: bool = True) -> Pass:
    """Plan every example on the current cost; its regression rows, margin loss and slack."""
    rows, targets, slack = [], [], np.zeros(len(examples))
    missed = visible = 0
    for i, ex in enumerate(examples):
        cost = _costs(model, ex, cfg)
        plain = planner.plan_states(cost, ex.terminal, ex.space.blocked)
        m, v = misses(ex, plain.xy, cfg)
        missed, visible = missed + m, visible + v
        if not want_rows:
            continue
        aug = plain
        if cfg.margin > 0:
            aug_cost = np.where(ex.far & ex.space.visible, cost * np.float32(np.exp(-cfg.margin)), cost)
            aug = planner.plan_states(aug_cost, ex.terminal, ex.space.blocked)
        example = (ex.cells, ex.inside, ex.xy) if cfg.corridor is None else \
            corridor_example(planner, cost, ex, cfg.corridor)
        alt = cfg.alternate_cost * cfg.planner.dt
        slack[i] = max(0.0, path_cost(cost, *example, ex.terminal, cfg.planner, planner.dl, alt) - aug.cost)
        r, y = visit_rows(ex, aug, example, cfg.tolerance)
        rows.append(r)
        targets.append(y)
    f = len(model.features)
    return Pass(np.concatenate(rows) if rows else np.zeros((0, f)), np.concatenate(targets) if targets else
                np.zeros(0), missed, visible, slack)


# ---- the projection and the update --------------------------------------------------------------
def sample_weights(targets: np.ndarray, balanced: bool) -> np.ndarray:
    """Each row's weight: 1, or (balanced) such that the positive and the negative targets each weigh half."""
    w = np.ones(len(targets))
    if balanced:
        n = len(targets)
        for side in (targets > 0, targets < 0):
            if side.any():
                w[side] = 0.5 * n / side.sum()
    return w


def least_squares(x: np.ndarray, y: np.ndarray, w: np.ndarray, ridge: float) -> np.ndarray:
    """argmin_b sum w (y - x b)^2 + ridge * sum(w) * |b|^2 (numpy least squares)."""
    s = np.sqrt(w)[:, None]
    reg = np.sqrt(ridge * w.sum()) * np.eye(x.shape[1])
    a = np.concatenate([x * s, reg])
    b = np.concatenate([y * s[:, 0], np.zeros(x.shape[1])])
    return np.linalg.lstsq(a, b, rcond=None)[0]


def fit_tree(x: np.ndarray, y: np.ndarray, w: np.ndarray, depth: int, min_leaf: int, seed: int) -> Tree:
    """A weighted regression tree of the targets (scikit-learn), as a Tree."""
    from sklearn.tree import DecisionTreeRegressor  # lazy: scikit-learn is slow to import, and only trees need it

    est = DecisionTreeRegressor(max_depth=depth, min_samples_leaf=min_leaf, random_state=seed)
    return Tree.from_sklearn(est.fit(x, y, sample_weight=w))


def update(model: LearnedCost, rows: np.ndarray, targets: np.ndarray, cfg: LearchConfig, i: int) -> None:
    """log C += eta_i * R, R the projection of the targets onto the hypothesis space (in place)."""
    if not len(targets):
        return
    eta = cfg.eta / (1.0 + i) ** cfg.eta_decay
    w = sample_weights(targets, cfg.balanced)
    if cfg.hypothesis == "trees":
        model.trees.append((eta, fit_tree(rows, targets, w, cfg.tree_depth, cfg.tree_min_leaf, cfg.seed + i)))
        return
    if len(model.tree_features) < cfg.tree_features and i % cfg.tree_every == 0:
        model.tree_features.append(fit_tree(rows, targets, w, cfg.tree_depth, cfg.tree_min_leaf, cfg.seed + i))
        model.weights = np.append(model.weights, 0.0)
    model.weights = model.weights + eta * least_squares(model.expand(rows), targets, w, cfg.ridge)


# ---- learning, evaluation, filtering --------------------------------------------------------------
def _planner(cfg: LearchConfig, examples: list[Example]) -> StateCostPlanner:
    return StateCostPlanner(cfg.planner, examples[0].space.dl)


def evaluate(model: LearnedCost, examples: list[Example], cfg: LearchConfig) -> float:
    """The margin loss of a cost on examples: the share of visible demonstrated states its plans miss."""
    return gradient_pass(_planner(cfg, examples), model, examples, cfg, want_rows=False).loss


def learn(examples: list[Example], cfg: LearchConfig, val: list[Example] | None = None, progress: bool = True,
          desc: str = "learch") -> LearnedCost:
    """Dynamic LEARCH from the zero cost; history: train_loss (and val_loss) before each iteration and after the
    last one, objective (the mean slack) per iteration."""
    model = LearnedCost.zero(cfg.features, cfg.planner, cfg.risk, settings=cfg.feature_settings())
    planner = _planner(cfg, examples)
    hist = {"train_loss": [], "objective": []}
    if val:
        hist["val_loss"] = []
    bar = tqdm(range(cfg.iterations), desc=desc, unit="iteration", disable=not progress, leave=False)
    for i in bar:
        ps = gradient_pass(planner, model, examples, cfg)
        hist["train_loss"].append(ps.loss)
        hist["objective"].append(float(ps.slack.mean()))
        if val:
            hist["val_loss"].append(evaluate(model, val, cfg))
        update(model, ps.rows, ps.targets, cfg, i)
        bar.set_postfix(loss=f"{ps.loss:.3f}", **({"val": f"{hist['val_loss'][-1]:.3f}"} if val else {}))
    hist["train_loss"].append(evaluate(model, examples, cfg))
    if val:
        hist["val_loss"].append(evaluate(model, val, cfg))
    model.history = hist
    return model


def outliers(slack: np.ndarray, k: float, max_share: float) -> np.ndarray:
    """(n,) bool: slack above median + k * MAD (scaled to a normal's sigma), at most max_share of them (largest)."""
    med = float(np.median(slack))
    mad = 1.4826 * float(np.median(np.abs(slack - med)))
    out = slack > med + k * max(mad, 1e-3)
    cap = int(np.floor(max_share * len(slack)))
    if out.sum() > cap:
        keep_out = np.argsort(-np.where(out, slack, -np.inf), kind="stable")[:cap]
        out = np.zeros(len(slack), bool)
        out[keep_out] = True
    return out


def filter_examples(examples: list[Example], cfg: LearchConfig, progress: bool = True):
    """Per demonstration, learn with an over-expressive hypothesis (regression trees of filter_depth) on all its
    timesteps, and drop those whose slack under it is an outlier -> (kept, dropped) Examples."""
    fcfg = dataclasses.replace(cfg, hypothesis="trees", tree_depth=cfg.filter_depth, tree_features=0,
                               iterations=cfg.filter_iterations, filter_k=None, tree_min_leaf=5)
    kept, dropped = [], []
    demos = sorted({ex.demo for ex in examples})
    for d in tqdm(demos, desc="filter", unit="demo", disable=not progress, leave=False):
        mine = [ex for ex in examples if ex.demo == d]
        model = learn(mine, fcfg, progress=False)
        slack = gradient_pass(_planner(fcfg, mine), model, mine, fcfg).slack
        out = outliers(slack, cfg.filter_k, cfg.filter_max)
        kept += [ex for ex, o in zip(mine, out) if not o]
        dropped += [ex for ex, o in zip(mine, out) if o]
    return kept, dropped


def train(demos: list[Demonstration], cfg: LearchConfig, val_demos: list[Demonstration] | None = None,
          progress: bool = True) -> LearnedCost:
    """Learn a cost from demonstrations (filtered first when cfg.filter_k is set), validated on val_demos."""
    examples = prepare(demos, cfg, progress)
    dropped = []
    if cfg.filter_k is not None:
        examples, dropped = filter_examples(examples, cfg, progress)
    val = prepare(val_demos, cfg, progress, "validation features") if val_demos else None
    model = learn(examples, cfg, val, progress)
    model.settings["learch"] = dataclasses.asdict(cfg)
    model.settings["training"] = {
        "demonstrations": [str(d.path) if d.path else f"#{i}" for i, d in enumerate(demos)],
        "validation": [str(d.path) if d.path else f"#{i}" for i, d in enumerate(val_demos or [])],
        "timesteps": len(examples), "filtered": [[ex.demo, ex.index] for ex in dropped]}
    return model


# ---- against a known cost (synthetic experts) -------------------------------------------------------
def weight_correlation(model: LearnedCost, hidden: LearnedCost) -> float:
    """Pearson correlation of the learned and the hidden weights over the base features other than the constant
    (which trades off against the terminal cost, not against the other features)."""
    names = [n for n in model.features if n != "constant"]
    a = np.array([model.weight_dict()[n] for n in names])
    b = np.array([hidden.weight_dict().get(n, 0.0) for n in names])
    if a.std() == 0 or b.std() == 0:
        return 0.0
    return float(np.corrcoef(a, b)[0, 1])


def cost_correlation(model: LearnedCost, hidden: LearnedCost, examples: list[Example], cfg: LearchConfig) -> float:
    """Pearson correlation of the learned and the hidden log C over the visible states of examples (trees too)."""
    idx = {n: i for i, n in enumerate(cfg.features)}
    a, b = [], []
    for ex in examples:
        f = ex.space.features[ex.space.visible]
        a.append(model.log_cost(f))
        b.append(hidden.log_cost(f[:, [idx[n] for n in hidden.features]]))
    a, b = np.concatenate(a), np.concatenate(b)
    return 0.0 if a.std() == 0 or b.std() == 0 else float(np.corrcoef(a, b)[0, 1])
