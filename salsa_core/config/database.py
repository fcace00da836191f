"""Descriptor database settings."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class DatabaseConfig(Section):
    top_k: int = Field(
        5, ge=1, le=100,
        description="candidates returned per query at most (Scan Context: each gets ICP); SALSA keyframes take "
        "salsa_gates.rerank_top_k instead",
    )
    preselect: int = Field(
        20, ge=1, le=1000,
        description="entries pre-selected by L2 on the retrieval key before the full comparison; "
        "fewer than top_k caps the candidates at this number",
    )
    exclude_recent_s: float = Field(
        30.0, ge=0.0,
        description="entries of the query's session are searched only when stamped before the "
        "query stamp minus this (s); entries of other sessions are always searched",
    )
    exclude_recent_keyframes: int = Field(
        0, ge=0,
        description="entries of the query's session are searched only when their keyframe id is "
        "below the query id minus this (0: only keyframes before the query)",
    )
    max_distance: float | None = Field(
        None, gt=0.0,
        description="candidates with a descriptor distance above this are dropped (the "
        "descriptor's unit: L2 for SALSA, cosine distance for Scan Context); None = keep all",
    )
    initial_capacity: int = Field(256, ge=1, le=10_000_000, description="entries allocated at first; the key matrix doubles when full")
