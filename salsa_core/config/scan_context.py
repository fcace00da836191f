"""Scan Context baseline descriptor settings."""

from __future__ import annotations

from pydantic import Field

from salsa_core.config.base import Section


class ScanContextConfig(Section):
    num_rings: int = Field(20, ge=1, le=200, description="radial bins")
    num_sectors: int = Field(60, ge=4, le=720, description="azimuth bins")
    max_range_m: float = Field(80.0, gt=1.0, le=500.0, description="points beyond this horizontal range are ignored (m)")
    sensor_height_m: float = Field(1.73, ge=-10.0, le=10.0, description="added to z so bin heights are above ground (m)")
    search_ratio: float = Field(
        0.1,
        gt=0.0,
        le=1.0,
        description="fraction of the sectors searched around the sector-key alignment when comparing "
        "(0.1 = +-3 of 60 sectors, as in Scan Context; 1.0 = every shift)",
    )
