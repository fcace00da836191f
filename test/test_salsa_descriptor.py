"""SalsaDescriptor's turned views: closest-view comparison, the view for verification, storage form."""

import dataclasses

import numpy as np
import pytest

from salsa_core.config.database import DatabaseConfig
from salsa_core.database import DescriptorDatabase
from salsa_core.descriptor.salsa_descriptor import SalsaDescriptor, SalsaView


def _unit(rng, dim=8):
    vector = rng.normal(size=dim).astype(np.float32)
    return vector / np.linalg.norm(vector)


def _descriptor(rng, global_descriptor, turned_globals=(), points=5):
    keypoints = rng.normal(size=(points, 3)).astype(np.float32)
    features = rng.normal(size=(points, 16)).astype(np.float32)
    turned = tuple(
        SalsaView(np.pi * (k + 1) / len(turned_globals), g, keypoints + 1.0, features + 1.0) for k, g in enumerate(turned_globals)
    )
    return SalsaDescriptor(global_descriptor, keypoints, features, turned)


def test_compare_goes_through_the_closest_view_and_reports_its_yaw():
    rng = np.random.default_rng(0)
    entry = _descriptor(rng, _unit(rng))
    far, near = _unit(rng), entry.global_descriptor + 0.01
    query = _descriptor(rng, far, turned_globals=(near,))
    assert query.query_keys.shape == (2, 8)
    match = query.compare(entry)
    assert match.yaw_rad == pytest.approx(np.pi)
    assert match.distance == pytest.approx(float(np.linalg.norm(near - entry.global_descriptor)), rel=1e-5)
    assert _descriptor(rng, near, turned_globals=(far,)).compare(entry).yaw_rad == 0.0
    assert _descriptor(rng, near).compare(entry).yaw_rad is None  # no views: no yaw estimate
    shed = dataclasses.replace(_descriptor(rng, far), turned_views_shed=True)  # described while the worker was behind
    assert shed.compare(entry).yaw_rad == 0.0  # as the scan as seen, not one of ICP's evenly spaced yaws
    assert shed.for_storage().turned_views_shed is False and shed.view(np.pi).turned_views_shed is False


def test_view_returns_the_view_turned_closest_to_the_yaw():
    rng = np.random.default_rng(1)
    query = _descriptor(rng, _unit(rng), turned_globals=(_unit(rng),))
    turned = query.view(np.pi)
    np.testing.assert_array_equal(turned.keypoints, query.turned[0].keypoints)
    np.testing.assert_array_equal(turned.local_features, query.turned[0].local_features)
    assert turned.turned == ()
    np.testing.assert_array_equal(query.view(2.0).local_features, turned.local_features)  # 1.1 rad from pi, 2.0 from 0
    np.testing.assert_array_equal(query.view(-3.0).local_features, turned.local_features)  # wraps around
    for as_seen in (None, 0.0, 1.0, -1.2):
        np.testing.assert_array_equal(query.view(as_seen).local_features, query.local_features)
    plain = query.for_storage()
    assert plain.view(np.pi) is plain  # no turned views: the scan as seen, whatever the yaw


def test_storage_drops_views_and_retrieval_only_drops_local_features():
    rng = np.random.default_rng(2)
    query = _descriptor(rng, _unit(rng), turned_globals=(_unit(rng), _unit(rng)))
    assert query.for_storage().turned == () and query.for_storage().keypoints is query.keypoints
    light = query.without_local_features()
    np.testing.assert_array_equal(light.query_keys, query.query_keys)
    assert light.keypoints.shape == (0, 3) and all(view.local_features.shape == (0, 16) for view in light.turned)


def test_database_preselects_through_every_query_view_and_stores_entries_without_views():
    """With pre-selection of one entry, the entry only the turned view is close to must still be
    the one pre-selected and returned."""
    rng = np.random.default_rng(3)
    database = DescriptorDatabase(DatabaseConfig(exclude_recent_s=0.0, preselect=1, top_k=1))
    target = _unit(rng)
    decoy = target + 0.3 * _unit(rng)
    database.add(0, 0.0, _descriptor(rng, target, turned_globals=(_unit(rng),)))
    database.add(1, 0.0, _descriptor(rng, decoy / np.linalg.norm(decoy)))
    assert database.descriptor(0).turned == ()
    query = _descriptor(rng, -target, turned_globals=(target + 0.01,))
    (found,) = database.query(5, 1.0, query)
    assert found.match_id == 0 and found.match.yaw_rad == pytest.approx(np.pi)
    (as_seen_only,) = database.query(5, 1.0, query.for_storage())
    assert as_seen_only.match_id == 1
