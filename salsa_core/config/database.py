"""Descriptor database settings."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class DatabaseConfig(Section):
    top_k: int = Field(5, ge=1, le=100, description="candidates returned per query")
    preselect: int = Field(20, ge=1, le=1000, description="entries pre-selected by retrieval key before the full comparison")
    exclude_recent_s: float = Field(30.0, ge=0.0, description="entries newer than query stamp minus this are not searched (s)")
    exclude_recent_keyframes: int = Field(0, ge=0, description="the most recent N keyframes are not searched")
    max_distance: float | None = Field(None, gt=0.0, description="candidates with descriptor distance above this are dropped; None = keep all")
