"""The training losses on hand-made cases."""

import pytest
import torch
import torch.nn.functional as F

from salsa_core.config.train import LossConfig
from salsa_core.train.losses import batch_centred, batch_whitened, global_loss_space, hardest_contrastive_loss, triplet_loss


def _unit(*rows):
    return F.normalize(torch.tensor(rows, dtype=torch.float32), dim=1)


def test_triplet_satisfying_the_margin_gives_zero_loss():
    query, positive, negative = _unit([1.0, 0.0]), _unit([0.99, 0.05]), _unit([0.0, 1.0])
    assert triplet_loss(query, positive, negative, margin=0.1).item() == 0.0


def test_swapped_triplet_gives_the_hinge_value():
    query, positive, negative = _unit([1.0, 0.0]), _unit([0.0, 1.0]), _unit([1.0, 0.0])
    # |q - p|^2 = 2, |q - n|^2 = 0: loss = 2 - 0 + 0.1
    assert abs(triplet_loss(query, positive, negative, margin=0.1).item() - 2.1) < 1e-6


def test_triplet_inside_the_margin_is_penalised_and_gradient_pulls_the_positive():
    query = _unit([1.0, 0.0])
    positive = _unit([0.8, 0.6]).requires_grad_(True)
    negative = _unit([0.6, 0.8])
    loss = triplet_loss(query, positive, negative, margin=0.5)
    assert loss.item() > 0.0
    loss.backward()
    # moving the positive towards the query (+x) must decrease the loss
    assert positive.grad[0, 0] < 0.0


def _pair_case(shift_negative: float):
    xyz = torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    features = torch.eye(3) * 3.0
    other = features.clone()
    other[2] = features[0] + shift_negative  # voxel 2 of b looks like voxel 0 of a
    pairs = torch.tensor([[0, 0], [1, 1], [2, 2]])
    return features, xyz, other, xyz.clone(), pairs


def test_local_loss_zero_when_matches_agree_and_negatives_are_far():
    features_a, xyz_a, features_b, xyz_b, pairs = _pair_case(0.0)
    features_b[2] = features_a[2]
    config = LossConfig(local_negative_margin=2.0)
    loss = hardest_contrastive_loss(features_a, xyz_a, features_b, xyz_b, pairs, config)
    assert loss.total.item() == 0.0  # matches identical, non-matches 3*sqrt(2) > 2 apart
    assert loss.num_pairs == 3


def test_local_loss_penalises_a_confusable_negative():
    features_a, xyz_a, features_b, xyz_b, pairs = _pair_case(0.0)
    config = LossConfig(local_negative_margin=2.0, negative_exclusion_radius_m=1.0)
    loss = hardest_contrastive_loss(features_a, xyz_a, features_b, xyz_b, pairs, config)
    assert loss.negative.item() > 0.0
    assert loss.positive.item() > 0.0  # pair (2, 2) no longer matches


def test_local_loss_excludes_spatially_near_negatives():
    # b's voxel 1 looks like a's voxel 0 but sits within the exclusion radius of the true match
    xyz = torch.tensor([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    features_a = torch.tensor([[3.0, 0.0], [0.0, 3.0]])
    features_b = torch.tensor([[3.0, 0.0], [3.0, 0.0]])
    pairs = torch.tensor([[0, 0]])
    near = hardest_contrastive_loss(features_a, xyz, features_b, xyz, pairs, LossConfig(negative_exclusion_radius_m=1.0))
    far = hardest_contrastive_loss(features_a, xyz, features_b, xyz, pairs, LossConfig(negative_exclusion_radius_m=0.1))
    assert near.negative.item() < far.negative.item()
    assert far.negative.item() > 0.0


def test_local_loss_without_pairs_is_zero_and_differentiable():
    features = torch.randn(4, 3, requires_grad=True)
    loss = hardest_contrastive_loss(features, torch.zeros(4, 3), features, torch.zeros(4, 3), torch.zeros((0, 2), dtype=torch.int64), LossConfig())
    loss.total.backward()
    assert loss.total.item() == 0.0 and features.grad is not None


def test_batch_centring_separates_descriptors_that_lie_almost_on_one_point():
    """Unit descriptors within ~1e-2 of one common direction: the plain triplet loss is about the
    margin whether a triplet is right or swapped; on the batch-centred descriptors a right
    triplet costs nothing and a swapped one does."""
    generator = torch.Generator().manual_seed(0)
    common = F.normalize(torch.randn(1, 32, generator=generator), dim=1)
    places = torch.randn(4, 32, generator=generator)
    query = places + 0.05 * torch.randn(4, 32, generator=generator)
    positive = places + 0.05 * torch.randn(4, 32, generator=generator)
    negative = torch.randn(4, 32, generator=generator)
    raw = F.normalize(common + 0.01 * torch.cat([query, positive, negative]), dim=1)
    q, p, n = raw[:4], raw[4:8], raw[8:]
    assert triplet_loss(q, p, n, 0.1) == pytest.approx(0.1, abs=0.01)
    assert triplet_loss(q, n, p, 0.1) == pytest.approx(0.1, abs=0.01)
    centred = batch_centred(raw)
    cq, cp, cn = centred[:4], centred[4:8], centred[8:]
    assert torch.allclose(centred.norm(dim=1), torch.ones(12))
    assert triplet_loss(cq, cp, cn, 0.1) == 0.0
    assert triplet_loss(cq, cn, cp, 0.1) > 0.5


def test_batch_whitening_is_blind_to_the_scale_of_the_spread():
    """Descriptors that all drift towards one point keep their batch-whitened directions, so the
    loss cannot be lowered to the margin by collapsing; a fixed-mean whitening loses them."""
    generator = torch.Generator().manual_seed(1)
    whitening = torch.randn(8, 16, generator=generator)
    centre = torch.randn(1, 16, generator=generator)
    spread = torch.randn(6, 16, generator=generator)
    wide, narrow = centre + spread, centre + 1e-3 * spread
    torch.testing.assert_close(batch_whitened(narrow, whitening), batch_whitened(wide, whitening), rtol=0, atol=1e-4)
    fixed_mean = wide.mean(dim=0, keepdim=True) + torch.randn(1, 16, generator=generator)
    collapsed = F.normalize((narrow - fixed_mean) @ whitening.t(), dim=1)
    assert (collapsed - collapsed[:1]).norm(dim=1).max() < 1e-2
    assert batch_whitened(wide, whitening).shape == (6, 8)


def test_loss_space_picks_the_transform_and_refuses_what_it_cannot_do():
    generator = torch.Generator().manual_seed(2)
    raw = F.normalize(torch.randn(5, 16, generator=generator), dim=1)
    whitening = torch.randn(8, 16, generator=generator)
    assert global_loss_space(raw, "raw") is raw
    torch.testing.assert_close(global_loss_space(raw, "centred"), batch_centred(raw))
    torch.testing.assert_close(global_loss_space(raw, "whitened", whitening), batch_whitened(raw, whitening))
    with pytest.raises(ValueError, match="PCA weight"):
        global_loss_space(raw, "whitened")
    with pytest.raises(ValueError, match="unknown global_space"):
        global_loss_space(raw, "cosine")


def test_hardest_negatives_closer_than_the_positives_make_shrinking_the_spread_lower_the_raw_loss():
    """Why the raw triplet loss collapses: when the mined negatives lie closer than the positives,
    scaling every descriptor's offset from the common point by s < 1 lowers the hinge towards the
    margin, so gradient descent shrinks the spread; the centred loss does not change with s."""
    generator = torch.Generator().manual_seed(3)
    common = F.normalize(torch.randn(1, 32, generator=generator), dim=1)
    query = torch.randn(6, 32, generator=generator)
    negative = query + 0.5 * torch.randn(6, 32, generator=generator)
    positive = query + 2.0 * torch.randn(6, 32, generator=generator)
    offsets = torch.cat([query, positive, negative])

    def losses(scale):
        raw = F.normalize(common + scale * 1e-2 * offsets, dim=1)
        centred = batch_centred(raw)
        return float(triplet_loss(raw[:6], raw[6:12], raw[12:], 0.1)), float(triplet_loss(centred[:6], centred[6:12], centred[12:], 0.1))

    (raw_wide, centred_wide), (raw_narrow, centred_narrow) = losses(1.0), losses(0.1)
    assert 0.1 < raw_narrow < raw_wide
    assert centred_narrow == pytest.approx(centred_wide, rel=0.02)


def test_corresponding_voxels_are_never_negatives_whatever_the_exclusion_radius():
    """The hardest negative is the hardest non-corresponding feature: a voxel's own match, and any
    other voxel paired with the same voxel, are not negatives even when the exclusion radius is
    too small to cover them (0 m; 0.15 m with two voxels of b 0.18 m apart paired with one of a)."""
    # a0 <-> b0 identical features; b1, 10 m away, is 3 apart in feature space (beyond the 2.0 margin)
    features_a, xyz_a = torch.tensor([[0.0, 0.0]]), torch.tensor([[0.0, 0.0, 0.0]])
    features_b, xyz_b = torch.tensor([[0.0, 0.0], [3.0, 0.0]]), torch.tensor([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0]])
    loss = hardest_contrastive_loss(features_a, xyz_a, features_b, xyz_b, torch.tensor([[0, 0]]), LossConfig(negative_exclusion_radius_m=0.0))
    assert loss.negative.item() == 0.0  # a0's only negative is b1 (3 > 2); b0 has none (a0 is its match)
    # b1 at 1.0 in feature space from a0: (2 - 1)^2 = 1 for a -> b, no negative for b -> a: mean 0.5
    features_b[1] = torch.tensor([1.0, 0.0])
    loss = hardest_contrastive_loss(features_a, xyz_a, features_b, xyz_b, torch.tensor([[0, 0]]), LossConfig(negative_exclusion_radius_m=0.0))
    assert loss.negative.item() == pytest.approx(0.5)
    # b0 and b1 (0.18 m apart) both match a0 at 0.09 m: pairs (0, 0), (0, 1); b1 is no negative of a0
    xyz_a = torch.tensor([[0.09, 0.0, 0.0]])
    xyz_b = torch.tensor([[0.0, 0.0, 0.0], [0.18, 0.0, 0.0]])
    features_b = torch.tensor([[0.0, 0.0], [0.5, 0.0]])
    pairs = torch.tensor([[0, 0], [0, 1]])
    loss = hardest_contrastive_loss(features_a, xyz_a, features_b, xyz_b, pairs, LossConfig(negative_exclusion_radius_m=0.15))
    assert loss.negative.item() == 0.0
    assert loss.positive.item() == pytest.approx((0.25 - 0.1) / 2)  # pair (0, 1): 0.5^2 - 0.1; pair (0, 0): 0
