"""Sparse convolutions equal dense torch convolutions evaluated at the active voxels."""

import pytest
import torch
import torch.nn.functional as F

from salsa_core.descriptor import sparse_tensor
from salsa_core.descriptor.sparse_conv import SparseConv3d, SparseInverseConv3d, SubMConv3d, sparse_convolution
from salsa_core.descriptor.sparse_tensor import SparseLevel

GRID = 8


@pytest.fixture
def cloud():
    """About 150 active voxels in an 8^3 grid, 4 float64 channels."""
    generator = torch.Generator().manual_seed(0)
    coords = (torch.rand((GRID, GRID, GRID), generator=generator) < 0.3).nonzero()
    level = SparseLevel(coords, torch.zeros(len(coords), dtype=torch.int64), coords.float(), 1)
    features = torch.randn((len(coords), 4), generator=generator, dtype=torch.float64, requires_grad=True)
    return coords, level, features


def _dense(coords: torch.Tensor, features: torch.Tensor, size: int) -> torch.Tensor:
    """(1, C, size, size, size) grid with ``features`` at ``coords``, zeros elsewhere."""
    grid = features.new_zeros((1, features.shape[1], size, size, size))
    grid[0, :, coords[:, 0], coords[:, 1], coords[:, 2]] = features.t()
    return grid


def _at(dense: torch.Tensor, coords: torch.Tensor) -> torch.Tensor:
    return dense[0][:, coords[:, 0], coords[:, 1], coords[:, 2]].t()


def _dense_weight(weight: torch.Tensor, side: int) -> torch.Tensor:
    """(K, C_in, C_out) -> conv3d layout (C_out, C_in, s, s, s)."""
    return weight.reshape(side, side, side, weight.shape[1], weight.shape[2]).permute(4, 3, 0, 1, 2)


def test_submanifold_conv_equals_dense_conv3d_forward_and_backward(cloud):
    coords, level, features = cloud
    conv = SubMConv3d(4, 5).double()
    sparse_out = conv(features, level)
    reference_input = features.detach().clone().requires_grad_()
    reference_weight = conv.weight.detach().clone().requires_grad_()
    dense_out = _at(F.conv3d(_dense(coords, reference_input, GRID), _dense_weight(reference_weight, 3), padding=1), coords)
    torch.testing.assert_close(sparse_out, dense_out, rtol=1e-12, atol=1e-12)

    upstream = torch.randn_like(dense_out)
    (sparse_out * upstream).sum().backward()
    (dense_out * upstream).sum().backward()
    torch.testing.assert_close(features.grad, reference_input.grad, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(conv.weight.grad, reference_weight.grad, rtol=1e-12, atol=1e-12)


def test_strided_and_inverse_conv_equal_conv3d_and_conv_transpose3d(cloud):
    coords, level, features = cloud
    down, up = SparseConv3d(4, 6).double(), SparseInverseConv3d(6, 3).double()
    coarse = down(features, level)
    fine = up(coarse, level)
    coarse_coords = level.downsampled.coords

    dense_coarse = F.conv3d(_dense(coords, features, GRID), _dense_weight(down.weight, 2), stride=2)
    torch.testing.assert_close(coarse, _at(dense_coarse, coarse_coords), rtol=1e-12, atol=1e-12)
    occupied_cells = _dense(coords, torch.ones_like(features[:, :1]), GRID).view(4, 2, 4, 2, 4, 2).sum((1, 3, 5)) > 0
    assert len(coarse_coords) == int(occupied_cells.sum())  # one coarse voxel per occupied 2x2x2 cell

    transposed_weight = up.weight.reshape(2, 2, 2, 6, 3).permute(3, 4, 0, 1, 2)  # (C_in, C_out, 2, 2, 2)
    dense_fine = F.conv_transpose3d(_dense(coarse_coords, coarse, GRID // 2), transposed_weight, stride=2)
    torch.testing.assert_close(fine, _at(dense_fine, coords), rtol=1e-12, atol=1e-12)

    fine.sum().backward()
    reference = features.detach().clone().requires_grad_()
    dense_path = F.conv_transpose3d(
        _dense(coarse_coords, _at(F.conv3d(_dense(coords, reference, GRID), _dense_weight(down.weight.detach(), 2), stride=2), coarse_coords), GRID // 2),
        transposed_weight.detach(),
        stride=2,
    )
    _at(dense_path, coords).sum().backward()
    torch.testing.assert_close(features.grad, reference.grad, rtol=1e-12, atol=1e-12)


def test_gradcheck_of_the_submanifold_and_kernel_map_convolutions(cloud):
    _, level, features = cloud
    weight = SubMConv3d(4, 2).double().weight.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x, w: sparse_convolution(x, w, level.submanifold_map), (features, weight))
    strided = SparseConv3d(4, 3).double().weight.detach().clone().requires_grad_()
    assert torch.autograd.gradcheck(lambda x, w: sparse_convolution(x, w, level.downsample_map), (features, strided))


def _pairs(kernel_map) -> set[tuple[int, int, int]]:
    """{(input, output, offset)} of a kernel map, the identity offset's pairs included."""
    pairs = set()
    for k in range(kernel_map.kernel_volume):
        start, end = kernel_map.bounds[k], kernel_map.bounds[k + 1]
        pairs |= {(i, o, k) for i, o in zip(kernel_map.in_index[start:end].tolist(), kernel_map.out_index[start:end].tolist())}
    if kernel_map.identity_offset is not None:
        pairs |= {(i, i, kernel_map.identity_offset) for i in range(kernel_map.num_in)}
    return pairs


def test_submanifold_map_is_symmetric_and_lists_each_neighbour_once(cloud):
    coords, level, _ = cloud
    kernel_map = level.submanifold_map
    pairs = _pairs(kernel_map)
    assert len(pairs) == kernel_map.in_index.numel() + len(level)  # no pair listed twice, the centre not listed
    assert {(o, i, 26 - k) for i, o, k in pairs} == pairs
    cells = {tuple(c): n for n, c in enumerate(coords.tolist())}
    for i, o, k in pairs:
        delta = (k // 9 - 1, k // 3 % 3 - 1, k % 3 - 1)
        assert cells.get(tuple(a + d for a, d in zip(coords[o].tolist(), delta))) == i


def test_dense_grid_and_binary_search_neighbours_agree(cloud, monkeypatch):
    coords, _, _ = cloud
    batch = torch.zeros(len(coords), dtype=torch.int64)
    dense_map = SparseLevel(coords, batch, coords.float(), 1).submanifold_map
    monkeypatch.setattr(sparse_tensor, "DENSE_LOOKUP_MAX_CELLS", 0)
    searched_map = SparseLevel(coords, batch, coords.float(), 1).submanifold_map
    assert _pairs(dense_map) == _pairs(searched_map)
    assert dense_map.in_index.numel() > len(coords)  # neighbours were found, not just the centre


def test_clouds_of_a_batch_do_not_mix():
    generator = torch.Generator().manual_seed(1)
    coords_a = (torch.rand((6, 6, 6), generator=generator) < 0.4).nonzero()
    coords_b = (torch.rand((6, 6, 6), generator=generator) < 0.4).nonzero()  # overlaps a's voxels
    features_a = torch.randn((len(coords_a), 3), generator=generator, dtype=torch.float64)
    features_b = torch.randn((len(coords_b), 3), generator=generator, dtype=torch.float64)
    conv = SubMConv3d(3, 2).double()
    with torch.no_grad():
        alone_a = conv(features_a, SparseLevel(coords_a, torch.zeros(len(coords_a), dtype=torch.int64), coords_a.float(), 1))
        alone_b = conv(features_b, SparseLevel(coords_b, torch.zeros(len(coords_b), dtype=torch.int64), coords_b.float(), 1))
        batch = torch.cat([torch.zeros(len(coords_a)), torch.ones(len(coords_b))]).long()
        coords = torch.cat([coords_a, coords_b])
        together = conv(torch.cat([features_a, features_b]), SparseLevel(coords, batch, coords.float(), 2))
    torch.testing.assert_close(together, torch.cat([alone_a, alone_b]))


def test_downsampling_merges_voxels_and_averages_positions():
    coords = torch.tensor([[0, 0, 0], [1, 1, 1], [2, 0, 0], [3, 1, 0]])
    xyz = torch.tensor([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [2.0, 0.0, 0.0], [4.0, 2.0, 0.0]])
    level = SparseLevel(coords, torch.zeros(4, dtype=torch.int64), xyz, 1)
    coarse = level.downsampled
    assert coarse.coords.tolist() == [[0, 0, 0], [1, 0, 0]]
    torch.testing.assert_close(coarse.xyz, torch.tensor([[0.5, 0.5, 0.5], [3.0, 1.0, 0.0]]))
    kernel_map = level.downsample_map
    offsets = [k for k in range(8) for _ in range(kernel_map.bounds[k + 1] - kernel_map.bounds[k])]
    pairs = sorted(zip(kernel_map.in_index.tolist(), kernel_map.out_index.tolist(), offsets))
    assert pairs == [(0, 0, 0), (1, 0, 7), (2, 1, 0), (3, 1, 6)]


def test_invalid_coordinates_are_refused():
    with pytest.raises(ValueError, match="non-negative"):
        SparseLevel(torch.tensor([[-1, 0, 0]]), torch.zeros(1, dtype=torch.int64), torch.zeros(1, 3), 1)
    with pytest.raises(ValueError, match="fit the key"):
        SparseLevel(torch.tensor([[1 << 20, 0, 0]]), torch.zeros(1, dtype=torch.int64), torch.zeros(1, 3), 1)


def test_neighbour_maps_are_built_once_per_level_and_reused(monkeypatch):
    from salsa_core.descriptor.model import SalsaModelConfig, VoxelBatch, build_model
    from salsa_core.descriptor.preprocess import voxelize

    calls = {"neighbours": 0, "downsample": 0}
    neighbours, downsampled = SparseLevel._neighbours, SparseLevel._downsampled.func

    def counted_neighbours(self):
        calls["neighbours"] += 1
        return neighbours(self)

    def counted_downsampled(self):
        calls["downsample"] += 1
        return downsampled(self)

    monkeypatch.setattr(SparseLevel, "_neighbours", counted_neighbours)
    monkeypatch.setattr(SparseLevel, "_downsampled", sparse_tensor.cached_property(counted_downsampled))
    SparseLevel._downsampled.__set_name__(SparseLevel, "_downsampled")
    points = torch.rand((2000, 3), generator=torch.Generator().manual_seed(2)) * torch.tensor([30.0, 30.0, 4.0]) - torch.tensor([15.0, 15.0, 1.0])
    model = build_model(SalsaModelConfig(channels=(16, 32, 64), head_dim=8, num_tokens=32, mixer_tokens=8, pca_dim=16)).train()
    output = model(VoxelBatch.from_clouds([voxelize(points)]))
    assert calls == {"neighbours": 3, "downsample": 2}  # 3 levels, each map once, for 4+ convolutions per level
    output.local_features.sum().backward()  # the backward pass reuses the same maps
    assert calls == {"neighbours": 3, "downsample": 2}
