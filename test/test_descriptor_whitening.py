"""The learned whitening (PcaWhitening.fit_learned): what varies within a place is damped."""

import numpy as np
import pytest
import torch

from salsa_core.descriptor.pca import PcaWhitening

PLACES, IN_DIM, OUT_DIM = 60, 32, 16


def _observations(rng: np.random.Generator, places: np.ndarray) -> np.ndarray:
    """Descriptors of places: each place's signal (std 1, dims 0-9) plus a nuisance that changes with
    every scan (std 3, dims 10-19, e.g. what moving objects or the sensor's heading add) and noise."""
    observed = 0.05 * rng.normal(size=(len(places), IN_DIM))
    observed[:, :10] += places
    observed[:, 10:20] += 3.0 * rng.normal(size=(len(places), 10))
    return observed


def _top1(pca: PcaWhitening, map_descriptors: np.ndarray, queries: np.ndarray) -> float:
    """Share of queries whose nearest whitened map descriptor is their own place's."""
    with torch.no_grad():
        a = pca(torch.from_numpy(map_descriptors).float()).numpy()
        b = pca(torch.from_numpy(queries).float()).numpy()
    nearest = np.argmin(((b[:, None, :] - a[None, :, :]) ** 2).sum(axis=2), axis=1)
    return float(np.mean(nearest == np.arange(len(queries))))


def test_learned_whitening_damps_what_varies_between_scans_of_one_place():
    rng = np.random.default_rng(0)
    places = rng.normal(size=(PLACES, 10))
    first, second = _observations(rng, places), _observations(rng, places)
    training = np.concatenate([first, second])
    pairs = np.stack([np.arange(PLACES), PLACES + np.arange(PLACES)], axis=1)  # the two scans of each place
    learned = PcaWhitening(IN_DIM, OUT_DIM).fit_learned(training, pairs)
    plain = PcaWhitening(IN_DIM, OUT_DIM).fit(training)
    held_out_map, held_out_queries = _observations(rng, places), _observations(rng, places)  # new scans of the places
    assert _top1(learned, held_out_map, held_out_queries) > 0.9
    assert _top1(plain, held_out_map, held_out_queries) < 0.6  # PCA whitening gives the nuisance equal weight

    projected = (training @ learned.weight.double().numpy().T) + learned.bias.double().numpy()
    np.testing.assert_allclose(projected.mean(axis=0), 0.0, atol=1e-6)  # centred on the training mean


def test_learned_whitening_refuses_bad_pairs():
    x = np.random.default_rng(1).normal(size=(40, IN_DIM))
    with pytest.raises(ValueError, match="P >= 1"):
        PcaWhitening(IN_DIM, OUT_DIM).fit_learned(x, np.zeros((0, 2), dtype=np.int64))
    with pytest.raises(ValueError, match=r"\[0, 40\)"):
        PcaWhitening(IN_DIM, OUT_DIM).fit_learned(x, np.array([[0, 40]]))
    with pytest.raises(ValueError, match="more than 16 descriptors"):
        PcaWhitening(IN_DIM, OUT_DIM).fit_learned(x[:16], np.array([[0, 1]]))
