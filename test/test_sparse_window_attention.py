"""Window attention with contextual relative position encoding equals a brute-force reference."""

import math

import pytest
import torch

from salsa_core.descriptor.sphereformer import SphericalWindowAttention, build_level_windows
from salsa_core.descriptor.window_attention import (
    cartesian_to_spherical,
    exponential_split,
    partition_windows,
    window_attention,
)

GRID_LENGTH = 6
HEADS, HEAD_DIM = 2, 4


def _reference_split(difference: float, unit: float) -> int:
    """Signed exponential bin, written from its definition: bins [0,a) [a,2a) [2a,4a) [4a,6a) [6a,10a) ..."""
    edges = [0.0]
    width = unit
    while edges[-1] <= abs(difference):
        edges += [edges[-1] + width, edges[-1] + 2 * width]
        width *= 2
    level = max(i for i, edge in enumerate(edges) if edge <= abs(difference))
    return level if difference >= 0 else -level - 1


def _brute_force(positions, batch, window_size, q, k, v, tables, range_unit):
    """Per point: attention over every point of the same cloud and window, tables looked up per pair."""
    table_q, table_k, table_v = tables
    out = torch.zeros_like(q)
    size = torch.tensor(window_size, dtype=positions.dtype)
    origin = torch.stack([positions[batch == b].min(dim=0).values for b in range(int(batch.max()) + 1)])
    scaled = (positions - origin[batch]) / size
    window = torch.floor(scaled)
    cell = torch.floor((scaled - window) * GRID_LENGTH).long()
    length = table_q.shape[0]
    for i in range(len(positions)):
        members = [j for j in range(len(positions)) if batch[j] == batch[i] and torch.equal(window[j], window[i])]
        logits, values = [], []
        for j in members:
            rows = (cell[i] - cell[j] + GRID_LENGTH - 1).tolist()
            if range_unit is not None:
                split = _reference_split(float(positions[i, 2] - positions[j, 2]), range_unit)
                rows[2] = min(max(split + GRID_LENGTH, 0), length - 1)
            logit = (q[i] * k[j]).sum(-1)
            value = v[j].clone()
            for axis, row in enumerate(rows):
                logit = logit + (q[i] * table_q[row, axis]).sum(-1) + (k[j] * table_k[row, axis]).sum(-1)
                value = value + table_v[row, axis]
            logits.append(logit)
            values.append(value)
        weights = torch.softmax(torch.stack(logits), dim=0)  # (M, H)
        out[i] = (weights.unsqueeze(-1) * torch.stack(values)).sum(0)
    return out


@pytest.fixture
def points():
    generator = torch.Generator().manual_seed(0)
    positions = torch.rand((160, 3), generator=generator, dtype=torch.float64) * torch.tensor([9.0, 9.0, 2.5], dtype=torch.float64) - 4.5
    batch = (torch.arange(160) >= 90).long()  # two clouds in the same space
    return positions, batch, generator


@pytest.mark.parametrize("radial", [False, True])
def test_window_attention_equals_brute_force(points, radial):
    positions, batch, generator = points
    if radial:
        positions = cartesian_to_spherical(positions)
        window_size, range_unit = [90.0, 60.0, 100.0], 0.2
    else:
        window_size, range_unit = [3.0, 3.0, 3.0], None
    partition = partition_windows(positions, batch, 2, torch.arange(len(positions)), window_size, GRID_LENGTH, 1000, range_unit)
    length = partition.table_length
    assert length == (2 * GRID_LENGTH if radial else 2 * GRID_LENGTH - 1)
    q, k, v = (torch.randn((len(positions), HEADS, HEAD_DIM), generator=generator, dtype=torch.float64, requires_grad=True) for _ in range(3))
    tables = [torch.randn((length, 3, HEADS, HEAD_DIM), generator=generator, dtype=torch.float64, requires_grad=True) for _ in range(3)]

    fast = window_attention(q, k, v, partition, *tables)
    reference = _brute_force(positions, batch, window_size, q, k, v, tables, range_unit)
    torch.testing.assert_close(fast, reference, rtol=1e-10, atol=1e-10)

    upstream = torch.randn(fast.shape, generator=generator, dtype=torch.float64)
    fast_grads = torch.autograd.grad((fast * upstream).sum(), [q, k, v, *tables])
    reference_grads = torch.autograd.grad((reference * upstream).sum(), [q, k, v, *tables])
    for fast_grad, reference_grad in zip(fast_grads, reference_grads):
        torch.testing.assert_close(fast_grad, reference_grad, rtol=1e-9, atol=1e-9)


def test_exponential_split_matches_its_definition():
    unit = 0.0125
    differences = torch.tensor([0.0, 0.3, 1.7, 2.2, 4.9, 9.3, 30.1, -0.3, -1.7, -6.1, -30.1, 0.005, -0.005]) * unit
    expected = [_reference_split(float(d), unit) for d in differences.double()]
    assert exponential_split(differences.double(), unit).tolist() == expected
    assert expected[:4] == [0, 0, 1, 2] and expected[7] == -1


def test_spherical_coordinates():
    xyz = torch.tensor([[1.0, 0.0, 0.0], [0.0, 2.0, 0.0], [0.0, 0.0, 3.0], [-1.0, -1.0, -math.sqrt(2.0)]])
    spherical = cartesian_to_spherical(xyz)
    torch.testing.assert_close(spherical[:, 0], torch.tensor([180.0, 270.0, 180.0, 45.0]))
    torch.testing.assert_close(spherical[:, 1], torch.tensor([90.0, 90.0, 0.0, 135.0]))
    torch.testing.assert_close(spherical[:, 2], torch.tensor([1.0, 2.0, 3.0, 2.0]))


def test_large_windows_are_split_into_chunks_covering_every_point_once():
    generator = torch.Generator().manual_seed(2)
    positions = torch.rand((500, 3), generator=generator) * 2.0  # one 3 m window
    partition = partition_windows(positions, torch.zeros(500, dtype=torch.int64), 1, torch.arange(500), [3.0] * 3, GRID_LENGTH, 64)
    slots = [bucket.index.flatten()[bucket.valid] for bucket in partition.buckets]
    assert max(bucket.index.shape[1] for bucket in partition.buckets) <= 64
    assert sorted(torch.cat(slots).tolist()) == list(range(500))
    assert torch.equal(torch.sort(partition.restore).values, torch.arange(500))


def test_partition_does_not_depend_on_the_point_order():
    generator = torch.Generator().manual_seed(3)
    positions = torch.rand((400, 3), generator=generator) * 6.0
    keys = torch.randperm(400, generator=generator)  # unique voxel keys
    permutation = torch.randperm(400, generator=generator)
    q, k, v = (torch.randn((400, HEADS, HEAD_DIM), generator=generator) for _ in range(3))
    tables = [torch.randn((2 * GRID_LENGTH - 1, 3, HEADS, HEAD_DIM), generator=generator) for _ in range(3)]
    batch = torch.zeros(400, dtype=torch.int64)
    original = window_attention(q, k, v, partition_windows(positions, batch, 1, keys, [3.0] * 3, GRID_LENGTH, 16), *tables)
    shuffled_partition = partition_windows(positions[permutation], batch, 1, keys[permutation], [3.0] * 3, GRID_LENGTH, 16)
    shuffled = window_attention(q[permutation], k[permutation], v[permutation], shuffled_partition, *tables)
    torch.testing.assert_close(shuffled, original[permutation], rtol=1e-5, atol=1e-6)


def test_sphereformer_attention_uses_half_the_heads_per_window_type():
    attention = SphericalWindowAttention(dim=64, head_dim=16, grid_length=GRID_LENGTH)
    assert attention.cubic_tables.query.shape == (2 * GRID_LENGTH - 1, 3, 2, 16)
    assert attention.radial_tables.query.shape == (2 * GRID_LENGTH, 3, 2, 16)
    xyz = torch.rand((50, 3)) * 20.0 - 10.0
    batch = torch.zeros(50, dtype=torch.int64)
    windows = build_level_windows(xyz, batch, 1, torch.arange(50), 3.0, (2.0, 2.0, 80.0), GRID_LENGTH, 64, 0.0125)
    assert attention(torch.randn(50, 64), windows).shape == (50, 64)
    with pytest.raises(ValueError, match="multiple of head_dim"):
        SphericalWindowAttention(dim=40, head_dim=16, grid_length=GRID_LENGTH)
    with pytest.raises(ValueError, match="at least 2 heads"):
        SphericalWindowAttention(dim=16, head_dim=16, grid_length=GRID_LENGTH)
