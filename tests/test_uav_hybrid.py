"""Hybrid MPC (49)-(58) as MIQP: daqp's branch and bound against brute-force enumeration."""

from __future__ import annotations

import itertools

import daqp
import numpy as np
import pytest

from agents.uav import hybrid
from agents.uav.geometry import (
    obstacle,
    point_tetra_distance,
    safety_area,
    vehicle_tetra,
)


def _tiny(N=3, soft=True):
    p = hybrid.HybridParams(N=N, delta=0.6, q_y=1.0, rel_subopt=0.0, incumbent=False)
    tet = obstacle([1.0, -0.5, -0.5], 1.0)
    prob = hybrid.HybridProblem(
        p0=np.zeros((1, 3)), r_prev=np.zeros((1, 3)),
        tracking=[hybrid.Tracking(((0, 1.0),), np.array([4.0, 0.3, 0.2]))],
        obstacles=[(0, tet, safety_area([1.0, -0.5, -0.5], 1.0) if soft else None)])
    return p, prob


def _brute(q):
    """Every binary assignment, each solved as a QP with the binaries fixed."""
    best = np.inf
    bins = np.nonzero(q.sense[:len(q.f)] == 16)[0]
    for assign in itertools.product((0.0, 1.0), repeat=len(bins)):
        bu, bl = q.bu.copy(), q.bl.copy()
        bu[bins] = bl[bins] = assign
        _, fval, flag, _ = daqp.solve(q.H, q.f, q.A, bu, bl, np.zeros_like(q.sense))
        if flag == 1:
            best = min(best, fval)
    return best


@pytest.mark.parametrize(("soft", "N"), [(False, 5), (True, 3)])
def test_miqp_equals_brute_force_enumeration(soft, N):
    p, prob = _tiny(N=N, soft=soft)
    q = hybrid.build(prob, p)
    assert 2 <= q.n_bin <= 14
    _, fval, flag, _ = daqp.solve(q.H, q.f, q.A, q.bu, q.bl, q.sense)
    assert flag == 1
    assert fval == pytest.approx(_brute(q), abs=1e-7)
    # The relaxation is strictly better: the binaries matter in this instance.
    relaxed = daqp.solve(q.H, q.f, q.A, q.bu, q.bl, np.zeros_like(q.sense))[1]
    assert relaxed < fval - 1e-3


def test_plan_keeps_out_of_the_obstacle_and_pays_for_the_safety_area():
    p, prob = _tiny(N=6)
    sol = hybrid.solve(prob, p)
    assert sol.status == "optimal"
    P = hybrid.positions(prob, p, sol.dR)[0]
    tet = prob.obstacles[0][1]
    assert all(not tet.contains(x, tol=1e-6) for x in P)
    assert np.all(np.abs(sol.dR) <= p.delta + 1e-9)
    # Without the obstacle the straight plan would go through it.
    free = hybrid.solve(hybrid.HybridProblem(prob.p0, prob.r_prev, prob.tracking), p)
    Pf = hybrid.positions(prob, p, free.dR)[0]
    assert any(tet.contains(x) for x in Pf)


def test_incumbent_bound_keeps_the_optimum():
    """With the shifted previous plan as fval_bound the optimum is the same (a wrong shift of
    daqp's objective would cut it off and return the worse incumbent)."""
    p, prob = _tiny(N=6)
    first = hybrid.solve(prob, p)
    prev = first.dR.copy()
    prev[:, 1:] = first.dR[:, :-1]  # shifted back by one: the solver shifts it forward again
    with_inc = hybrid.solve(hybrid.HybridProblem(prob.p0, prob.r_prev, prob.tracking,
                                                 prob.obstacles, previous=prev),
                            hybrid.HybridParams(**{**p.__dict__, "incumbent": True}))
    assert with_inc.status == "optimal"
    assert with_inc.cost == pytest.approx(first.cost, abs=1e-6)


def test_incumbent_and_evaluate_plan():
    p, prob = _tiny(N=6)
    p = hybrid.HybridParams(**{**p.__dict__, "incumbent": True})
    first = hybrid.solve(prob, p)
    q = hybrid.build(prob, p)
    _, cost = hybrid.evaluate_plan(q, prob, p, first.dR)
    assert cost + q.const == pytest.approx(first.cost, rel=1e-6, abs=1e-6)
    # A plan through the obstacle is rejected.
    straight = np.zeros((1, 6, 3))
    straight[0, :, 0] = p.delta
    assert hybrid.evaluate_plan(q, prob, p, straight) is None


def test_tight_big_m_and_pruning_do_not_change_the_optimum():
    p, prob = _tiny(N=5)
    base = hybrid.solve(prob, hybrid.HybridParams(**{**p.__dict__}))
    loose = hybrid.solve(prob, hybrid.HybridParams(**{**p.__dict__, "tight_big_m": False,
                                                      "prune": False}))
    assert loose.n_bin > base.n_bin
    assert base.cost == pytest.approx(loose.cost, abs=1e-5)


def test_geometry():
    o = obstacle([0, 0, 0], 0.5)
    assert o.contains(o.centroid) and not o.contains([5.1, 0, 0])
    assert point_tetra_distance([6.0, 0.0, 0.0], o) == pytest.approx(1.0)
    s = safety_area([0, 0, 0], 0.5)
    assert all(s.contains(v, tol=-1e-9) for v in o.vertices)
    big = o.inflated(0.5)
    ball = o.centroid + np.array([0.0, 0.0, -o.centroid[2] - 0.49])  # 0.49 below the base
    assert big.contains(ball) and not o.contains(ball)
    v = vehicle_tetra([1.0, 2.0, 3.0], 1.3)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(200, 3))
    d = 1.29 * d / np.linalg.norm(d, axis=1, keepdims=True)
    assert all(v.contains(np.array([1.0, 2.0, 3.0]) + x) for x in d)
    assert min(v.b - v.A @ np.array([1.0, 2.0, 3.0])) == pytest.approx(1.3)


def test_shorter_binary_horizon_constrains_only_the_first_positions():
    p, prob = _tiny(N=6, soft=False)
    full = hybrid.solve(prob, p)
    short_p = hybrid.HybridParams(**{**p.__dict__, "N_bin": 4})
    short = hybrid.solve(prob, short_p)
    assert 0 < short.n_bin < full.n_bin
    P = hybrid.positions(prob, short_p, short.dR)[0]
    tet = prob.obstacles[0][1]
    assert all(not tet.contains(x, tol=1e-6) for x in P[:4])
    assert short.cost <= full.cost + 1e-9  # a relaxation of the full problem


def _crossing_team(seed: int, coupled: bool) -> hybrid.HybridProblem:
    """Vehicles 1 and 2 swap places (their straight plans meet), vehicle 0 flies alone."""
    rng = np.random.default_rng(seed)
    p0 = np.array([[0.0, 8.0, 0.0], [0.0, 0.0, 0.0], [4.0, 0.0, 0.0]])
    p0[1:] += rng.uniform(-0.3, 0.3, size=(2, 3))
    tracking = [hybrid.Tracking(((0, 1.0),), np.array([3.0, 9.0, 1.0])),
                hybrid.Tracking(((1, 1.0),), p0[2].copy()),
                hybrid.Tracking(((2, 1.0),), p0[1].copy())]
    if coupled:  # vehicle 2 also keeps an offset from vehicle 0's predicted position
        tracking.append(hybrid.Tracking(((2, 1.0), (0, -1.0)), np.array([4.0, -8.0, 0.0])))
    pair = vehicle_tetra(np.zeros(3), 1.0)
    tet = obstacle([1.5, 3.0, -1.0], 1.0)
    return hybrid.HybridProblem(
        p0=p0, r_prev=p0.copy(), tracking=tracking,
        obstacles=[(v, tet, None) for v in range(3)],
        pairs=[(0, 1, pair), (0, 2, pair), (1, 2, pair)])


@pytest.mark.parametrize("coupled", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lazy_vehicle_pairs_give_the_optimum_of_the_full_miqp(seed, coupled):
    """Pairs added where the plan violates them, vehicles solved apart where nothing links
    them: the same optimal cost as one MIQP with every pair (branch and bound exact)."""
    prob = _crossing_team(seed, coupled)
    p = hybrid.HybridParams(N=5, delta=0.6, q_y=1.0, rel_subopt=0.0, incumbent=False)
    full = hybrid.solve(prob, p)
    lazy = hybrid.solve(prob, hybrid.HybridParams(**{**p.__dict__, "lazy_pairs": True}))
    assert full.status == lazy.status == "optimal"
    # The relaxation without pairs is violated here: the lazy solve needed a second round.
    assert lazy.solves > (2 if coupled else 3) and lazy.pairs_added > 0
    assert lazy.cost == pytest.approx(full.cost, rel=1e-7, abs=1e-7)
    P = hybrid.positions(prob, p, lazy.dR)
    for a, b, t in prob.pairs:
        assert all(not t.contains(P[a, j] - P[b, j], tol=1e-6) for j in range(p.N))
