"""The cell-list neighbour search against brute force."""

import torch
from hypothesis import given, settings
from hypothesis import strategies as hs

from crowdflow.mpm.neighbours import neighbour_pairs


def brute_force(x, radius):
    d = torch.cdist(x, x)
    i, j = torch.nonzero((d < radius) & ~torch.eye(len(x), dtype=torch.bool), as_tuple=True)
    return set(zip(i.tolist(), j.tolist()))


def as_set(i, j):
    pairs = list(zip(i.tolist(), j.tolist()))
    assert len(pairs) == len(set(pairs)), "a pair is listed twice"
    return set(pairs)


@settings(max_examples=60, deadline=None)
@given(n=hs.integers(0, 120), radius=hs.floats(0.05, 3.0), spread=hs.floats(0.1, 50.0), seed=hs.integers(0, 999))
def test_cell_list_finds_exactly_the_brute_force_pairs(n, radius, spread, seed):
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(n, 2, generator=g, dtype=torch.float64) - 0.5) * spread
    assert as_set(*neighbour_pairs(x, radius)) == brute_force(x, radius)


def test_pairs_once_lists_each_unordered_pair_once():
    from crowdflow.mpm.neighbours import neighbour_pairs_once

    g = torch.Generator().manual_seed(3)
    x = torch.rand(300, 2, generator=g, dtype=torch.float64) * 5
    i, j = neighbour_pairs_once(x, 0.4)
    listed = [tuple(sorted(p)) for p in zip(i.tolist(), j.tolist())]
    assert len(listed) == len(set(listed))
    assert set(listed) == {p for p in brute_force(x, 0.4) if p[0] < p[1]}


def test_people_at_the_same_spot_are_neighbours_of_each_other():
    x = torch.tensor([[1.0, 1.0], [1.0, 1.0], [1.0, 1.0], [5.0, 5.0]])
    assert as_set(*neighbour_pairs(x, 0.5)) == {(a, b) for a in range(3) for b in range(3) if a != b}


def test_negative_coordinates_and_float32_work():
    x = torch.tensor([[-10.0, -10.0], [-10.2, -10.0], [10.0, 10.0]], dtype=torch.float32)
    assert as_set(*neighbour_pairs(x, 0.3)) == {(0, 1), (1, 0)}


def test_sparse_crowd_over_a_huge_area_costs_no_dense_bins():
    x = torch.tensor([[0.0, 0.0], [1e6, 1e6], [1e6 + 0.1, 1e6]], dtype=torch.float64)
    assert as_set(*neighbour_pairs(x, 0.5)) == {(1, 2), (2, 1)}


def test_verlet_list_gives_the_same_steps_as_a_fresh_cell_list_every_step():
    from crowdflow.mpm.step import step_full
    from crowdflow.mpm.testing import bench_case

    s0, scene, params = bench_case(400, per_cell=4.0, dtype=torch.float64)
    cached, fresh = s0, s0
    rebuilt = 0
    for _ in range(60):
        before = cached.neighbours
        cached, _ = step_full(cached, scene, params, 0.02)
        rebuilt += cached.neighbours is not before
        fresh, _ = step_full(fresh.replace(neighbours=None), scene, params, 0.02)
    assert 1 <= rebuilt < 30  # reused most steps, rebuilt when people moved
    assert torch.allclose(cached.x, fresh.x, atol=1e-12) and torch.allclose(cached.v, fresh.v, atol=1e-12)


def test_verlet_list_is_rebuilt_when_people_join():
    from crowdflow.mpm.neighbours import cached_pairs

    x = torch.rand(50, 2) * 3
    alive = torch.ones(50, dtype=torch.bool)
    i, j, cache = cached_pairs(x, alive, 0.5, None)
    assert cache.valid_for(x, alive, 0.5)
    assert not cache.valid_for(torch.cat((x, x[:2])), torch.ones(52, dtype=torch.bool), 0.5)
    assert not cache.valid_for(x + 0.2, alive, 0.5)
    within = {tuple(sorted(pair)) for pair in brute_force(x, 0.5)}
    listed = [tuple(sorted(pair)) for pair in zip(i.tolist(), j.tolist())]
    assert len(listed) == len(set(listed)) and within <= set(listed)  # each pair once, none missed
