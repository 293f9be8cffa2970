"""Static A*, the cost-to-go field and the time-expanded planner."""

from __future__ import annotations

import numpy as np
import pytest

from sogm.core.errors import SogmError
from sogm.planning import PlannerConfig, SpatiotemporalPlanner, astar_2d, cost_to_go, move_set
from sogm.planning.spatiotemporal import footprint_max, heap_dijkstra


def test_astar_goes_around_a_wall_and_matches_the_cost_to_go_field():
    risk = np.zeros((30, 30))
    blocked = np.zeros((30, 30), bool)
    blocked[5:30, 15] = True  # a wall with a gap at the top
    p = astar_2d(risk, (25, 5), (25, 25), blocked, dl=0.1)
    assert p.found and tuple(p.cells[0]) == (25, 5) and tuple(p.cells[-1]) == (25, 25)
    assert not blocked[p.cells[:, 0], p.cells[:, 1]].any()
    assert p.cells[:, 0].min() < 5  # went through the gap
    steps = np.abs(np.diff(p.cells, axis=0))
    assert steps.max() == 1
    ctg = cost_to_go(risk, (25, 25), blocked, dl=0.1)
    assert ctg[25, 5] == pytest.approx(p.cost, rel=1e-9)
    assert np.isinf(ctg[blocked]).all()


def test_astar_prefers_low_risk_and_reports_no_path():
    risk = np.zeros((21, 21))
    risk[8:13, 3:18] = 1.0  # a risky band across the straight line
    straight = astar_2d(risk, (10, 0), (10, 20), weight=0.0)
    careful = astar_2d(risk, (10, 0), (10, 20), weight=10.0)
    assert risk[tuple(careful.cells.T)].sum() < risk[tuple(straight.cells.T)].sum()
    walled = np.zeros((21, 21), bool)
    walled[:, 10] = True
    assert not astar_2d(risk, (10, 0), (10, 20), walled).found
    with pytest.raises(SogmError):
        astar_2d(risk, (10, 0), (40, 20))


def test_move_set_respects_the_speed_limit():
    m = move_set(1.0, 0.3, 0.12)
    assert tuple(m[0]) == (0, 0) and len(m) == 21
    assert np.all(np.hypot(m[:, 0], m[:, 1]) * 0.12 <= 0.3 + 1e-9)


def _moving_obstacle(h=15, t=41):
    risk = np.zeros((t, h, h), np.float32)
    for k in range(t):
        c = int(h - 1 - k * 0.3)
        risk[k, h // 2 - 2:h // 2 + 3, max(c - 2, 0):max(c + 3, 0)] = 1.0
    return risk


def test_sweep_is_exactly_the_time_expanded_dijkstra_optimum():
    rng = np.random.default_rng(0)
    planner = SpatiotemporalPlanner(PlannerConfig(dt=0.3, horizon=1.8), dl=0.12)
    for trial in range(3):
        dyn = _moving_obstacle() * rng.uniform(0.5, 1.0) + rng.uniform(0, 0.2, (41, 15, 15)).astype(np.float32)
        static = rng.uniform(0, 1, (15, 15)).astype(np.float32)
        blocked = rng.uniform(size=(15, 15)) < 0.1
        blocked[7, 7] = False
        terminal = cost_to_go(static, (7, 14), blocked, weight=planner.cfg.w_static)
        path = planner.plan(dyn, terminal, static, blocked=blocked)
        assert path.cost == pytest.approx(heap_dijkstra(planner, dyn, terminal, static, blocked=blocked), rel=1e-5)
        # the returned cells realise that cost
        cell, per_m = planner.cell_costs(dyn, static, blocked, terminal)
        moves = np.diff(path.cells, axis=0)
        lengths = np.hypot(moves[:, 0], moves[:, 1]) * 0.12
        real = sum(cell[k, r, c] + lengths[k] * per_m[r, c] for k, (r, c) in enumerate(path.cells[1:]))
        real += terminal[tuple(path.cells[-1])] / planner.cfg.v_max
        assert real == pytest.approx(path.cost, rel=1e-5)


def test_static_risk_is_charged_per_metre_so_corridors_are_entered():
    h = 61
    static = np.full((h, h), 0.6, np.float32)  # a uniformly risky corridor all the way to the goal
    terminal = cost_to_go(static, (h // 2, h - 1), weight=4.0)
    path = SpatiotemporalPlanner().plan(np.zeros((41, h, h)), terminal, static)
    assert path.cells[-1, 1] - path.cells[0, 1] >= 24  # ~2 cells per 0.3 s step towards the goal, no waiting


def test_a_goal_within_reach_is_reached_at_once_not_at_the_horizon():
    h = 41
    terminal = cost_to_go(np.zeros((h, h)), (h // 2, h // 2 + 8))  # ~1 m ahead, nothing in the way
    risk = np.zeros((41, h, h), np.float32)
    risk[:, h // 2 - 3:h // 2 + 4, h // 2 + 6:h // 2 + 11] = 0.01  # a faint forecast around the goal
    path = SpatiotemporalPlanner().plan(risk, terminal)
    at_goal = np.flatnonzero((path.cells == [h // 2, h // 2 + 8]).all(1))
    # there by ~1 s and stays: a plan that waits and arrives at the horizon would make a replanning robot wait
    # forever (it executes only the first steps of each plan)
    assert len(at_goal) and at_goal[0] * 0.3 <= 1.2 and (at_goal == np.arange(at_goal[0], len(path.cells))).all()


def test_footprint_max_covers_the_robot_disc():
    r = np.zeros((1, 11, 11), np.float32)
    r[0, 5, 5] = 1.0
    m = footprint_max(r, 0.3, 0.12)
    assert m[0, 5, 7] == 1.0 and m[0, 5, 8] == 0.0 and m[0, 7, 7] == 0.0


def test_robot_waits_or_dodges_a_person_instead_of_walking_into_them():
    h = 41
    risk = np.zeros((41, h, h), np.float32)
    for k in range(41):  # a person crossing the straight line to the goal, from below, at 1 m/s
        r = int(round(h // 2 - 12 + k * 0.1 / 0.12))
        rr, cc = np.mgrid[0:h, 0:h]
        risk[k] = np.clip(1 - np.hypot(rr - r, cc - (h // 2 + 8)) * 0.12 / 1.0, 0, 1) ** 2
    terminal = cost_to_go(np.zeros((h, h)), (h // 2, h - 1))
    planner = SpatiotemporalPlanner(PlannerConfig(w_risk=10.0))
    path = planner.plan(risk, terminal)
    t_idx = np.minimum(np.rint(path.t / 0.1).astype(int), 40)
    along = risk[t_idx, path.cells[:, 0], path.cells[:, 1]]
    naive = SpatiotemporalPlanner(PlannerConfig(w_risk=0.0)).plan(risk, terminal)
    naive_risk = risk[t_idx, naive.cells[:, 0], naive.cells[:, 1]]
    assert along.max() < 0.5 < naive_risk.max()
    assert np.all(np.hypot(*np.diff(path.xy, axis=0).T) <= 1.0 * 0.3 + 1e-9)  # speed limit
    v = path.velocity_at(0.9)
    assert np.hypot(*v) <= 1.0 + 1e-9


def test_planner_rejects_bad_shapes_and_configs():
    with pytest.raises(SogmError):
        SpatiotemporalPlanner().plan(np.zeros((41, 9, 9)), np.zeros((8, 8)))
    with pytest.raises(SogmError):
        PlannerConfig(dt=0.25)
