"""The SALSA place descriptor as the rest of the pipeline sees it.

The trained network is not invariant to yaw: a scan taken facing the other way along the same
road gets a distant global descriptor. A query descriptor therefore carries *turned views*, the
network's descriptors of the same scan rotated about the sensor z axis, and is compared with a
database entry through whichever view is closest. Database entries keep only the scan as seen
(``for_storage``). With the shipped weights, the 180° view raised SALSA Recall@1 at 5 m from
78.0 to 95.6% on held-out world 101 and from 94.4 to 98.0% on validation world 103 (README,
"Shipped SALSA weights"; ``salsa.num_turned_views: 0`` gives the former).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from salsa_core.types import DescriptorMatch, PlaceDescriptor


@dataclass(frozen=True)
class SalsaView:
    """The network's descriptors of a scan turned by ``yaw_rad`` about the sensor z axis.

    Attributes:
        yaw_rad: the turn applied to the points before the network (rad, counter-clockwise).
        global_descriptor: (D,) float32 unit vector of the turned scan.
        keypoints: (M, 3) float32 keypoints turned back into the scan's own sensor frame (m), so
            that poses estimated from them map the scan's points, whatever the view.
        local_features: (M, 16) float32 local descriptor per keypoint, of the turned scan.
    """

    yaw_rad: float
    global_descriptor: np.ndarray
    keypoints: np.ndarray
    local_features: np.ndarray


@dataclass(frozen=True)
class SalsaDescriptor:
    """Global and local SALSA descriptors of one scan.

    Attributes:
        global_descriptor: (D,) float32, L2-normalised (D = 256 after PCA whitening, 512 without).
        keypoints: (M, 3) float32 voxel coordinates in metres, sensor frame.
        local_features: (M, 16) float32 local descriptor per keypoint.
        turned: views of the scan turned about z (see the module docstring), tried when this
            descriptor is a query; empty for database entries.
        turned_views_shed: the query's turned views were left out (its keyframe was described while
            the worker was behind, ``DescriptorExtractor.compute_as_seen``): its matches get the
            yaw 0 of the scan as seen, as when that view is the closest, not an unknown yaw.
    """

    global_descriptor: np.ndarray
    keypoints: np.ndarray
    local_features: np.ndarray
    turned: tuple[SalsaView, ...] = ()
    turned_views_shed: bool = False

    @property
    def retrieval_key(self) -> np.ndarray:
        return self.global_descriptor

    @property
    def query_keys(self) -> np.ndarray:
        """(1 + len(turned), D) float32: the scan as seen, then each turned view's descriptor."""
        return np.stack([self.global_descriptor, *(view.global_descriptor for view in self.turned)])

    def compare(self, other: PlaceDescriptor) -> DescriptorMatch:
        """L2 distance to ``other``'s global descriptor through the closest view.

        ``yaw_rad`` is None without turned views (SALSA alone estimates no yaw); with them it is
        the closest view's turn (0.0 for the scan as seen), a coarse yaw of ``T_match_query``;
        0.0 when they were shed (``turned_views_shed``).
        """
        distances = np.linalg.norm(self.query_keys - np.asarray(other.retrieval_key)[None, :], axis=1)
        best = int(np.argmin(distances))
        if self.turned:
            yaw = 0.0 if best == 0 else self.turned[best - 1].yaw_rad
        else:
            yaw = 0.0 if self.turned_views_shed else None
        return DescriptorMatch(distance=float(distances[best]), yaw_rad=yaw)

    def view(self, yaw_rad: float | None) -> SalsaDescriptor:
        """The view whose turn is closest to ``yaw_rad`` (e.g. ``compare``'s yaw of a match), as a
        plain descriptor; None, or no turned views, gives the scan as seen. Keypoints are in this
        scan's sensor frame either way."""
        if yaw_rad is None or not self.turned:
            return self.for_storage()
        turns = np.array([0.0] + [view.yaw_rad for view in self.turned])
        gaps = np.abs(np.angle(np.exp(1j * (float(yaw_rad) - turns))))
        best = int(np.argmin(gaps))
        if best == 0:
            return self.for_storage()
        chosen = self.turned[best - 1]
        return SalsaDescriptor(chosen.global_descriptor, chosen.keypoints, chosen.local_features)

    def for_storage(self) -> SalsaDescriptor:
        """This descriptor without its turned views, as database entries keep it."""
        return replace(self, turned=(), turned_views_shed=False) if self.turned or self.turned_views_shed else self

    def without_local_features(self) -> SalsaDescriptor:
        """Global descriptors only (every view's), for retrieval without re-ranking (saves memory)."""
        empty_points = np.zeros((0, 3), dtype=np.float32)
        empty_features = np.zeros((0, self.local_features.shape[1]), dtype=np.float32)
        return SalsaDescriptor(
            self.global_descriptor,
            empty_points,
            empty_features,
            tuple(replace(view, keypoints=empty_points, local_features=empty_features) for view in self.turned),
        )
