"""The whole pipeline's configuration: one section per stage."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from salsa_core.config.base import Section
from salsa_core.config.database import DatabaseConfig
from salsa_core.config.keyframes import KeyframeConfig
from salsa_core.config.odometry import OdometryConfig
from salsa_core.config.pose_graph import PoseGraphConfig
from salsa_core.config.salsa import SalsaConfig
from salsa_core.config.scan_context import ScanContextConfig
from salsa_core.config.verification import (
    IcpConfig,
    IcpGatesConfig,
    RansacConfig,
    SalsaGatesConfig,
    SpectralGVConfig,
)


class PipelineConfig(Section):
    descriptor: Literal["scan_context", "salsa"] = Field("scan_context", description="place descriptor used for retrieval")
    worker: Literal["inline", "thread", "process"] = Field(
        "inline",
        description="where keyframe work (descriptor, retrieval, verification, optimisation) runs: inline in the scan call, "
        "on a worker thread (shares the GIL with odometry) or in a worker process (spawned, its own GIL) behind a queue of queue_size",
    )
    queue_size: int = Field(4, ge=1, le=1000, description="keyframes waiting for the worker thread or process at most (count)")
    worker_niceness: int = Field(
        19, ge=0, le=19, description="worker process only: added to its scheduling niceness, so that odometry gets the CPU first when cores are short (0 = same priority; 19, the lowest priority, measured p95 odometry latency 336 ms against 887 ms at 10 on 2 cores)"
    )
    worker_describe_ahead: bool = Field(
        True,
        description="worker process only: a second thread of the worker computes the next keyframe's descriptor while the current "
        "one is verified and optimised, so the two use both cores (the same results; the worker then holds up to 2 keyframes "
        "besides its queue)",
    )
    queue_full: Literal["drop", "wait"] = Field(
        "drop", description="when the worker queue is full: drop the keyframe with a warning (live) or wait for room (offline replay)"
    )
    shed_turned_views_at: int = Field(
        0, ge=0, le=1000,
        description="queue_full drop only: a SALSA keyframe queued while at least this many wait for the worker is described as seen "
        "only, without its turned query views (salsa.num_turned_views; about half the descriptor's cost), so that a worker falling "
        "behind sheds work before it drops keyframes; such a keyframe can still be found by later ones, but finds no "
        "opposite-direction revisit itself (keyframes; 0 = never, the default: at 2, on 2 cores at 64 beams and 10 Hz, it dropped "
        "fewer keyframes in total over three runs but closed fewer true loops in both runs scored against the truth)",
    )
    stamp_reference: Literal["sweep_end", "sweep_start"] = Field(
        "sweep_end",
        description="what a cloud's header stamp marks: its latest point (poses are stamped with it, as KISS-ICP's ROS node does) "
        "or its earliest point (the sweep duration is added)",
    )
    odometry: OdometryConfig = OdometryConfig()
    keyframes: KeyframeConfig = KeyframeConfig()
    scan_context: ScanContextConfig = ScanContextConfig()
    salsa: SalsaConfig = SalsaConfig()
    database: DatabaseConfig = DatabaseConfig()
    icp: IcpConfig = IcpConfig()
    icp_gates: IcpGatesConfig = IcpGatesConfig()
    spectral_gv: SpectralGVConfig = SpectralGVConfig()
    ransac: RansacConfig = RansacConfig()
    salsa_gates: SalsaGatesConfig = SalsaGatesConfig()
    pose_graph: PoseGraphConfig = PoseGraphConfig()

    def retrieval_database(self) -> DatabaseConfig:
        """The database settings the descriptor retrieves with: ``database`` as given for Scan Context;
        for SALSA its ``top_k`` replaced by ``salsa_gates.rerank_top_k`` (the candidates SpectralGV
        re-ranks) and ``preselect`` raised to it where lower."""
        if self.descriptor != "salsa":
            return self.database
        top_k = self.salsa_gates.rerank_top_k
        return self.database.model_copy(update={"top_k": top_k, "preselect": max(self.database.preselect, top_k)})
