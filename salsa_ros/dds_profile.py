"""The Fast DDS profile for large clouds on one host (``fastdds_large_data.xml`` beside this file).

Fast DDS reads ``FASTRTPS_DEFAULT_PROFILES_FILE`` (or ``FASTDDS_DEFAULT_PROFILES_FILE``) when a
process creates its first participant, so the profile must be chosen before ``rclpy.init``.
``use_large_data_profile`` points the variable at the packaged profile unless the user already
chose a profile or another RMW implementation; their choice always wins.
"""

from __future__ import annotations

import logging
import os
from collections.abc import MutableMapping
from pathlib import Path

LARGE_DATA_PROFILE = Path(__file__).with_name("fastdds_large_data.xml")
"""Fast DDS profile: a 16 MB shared-memory segment (whole clouds through shared memory) + UDPv4."""

PROFILE_VARIABLES = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FAST_DDS_RMW = "rmw_fastrtps_cpp"

logger = logging.getLogger(__name__)


def use_large_data_profile(env: MutableMapping[str, str] | None = None) -> Path | None:
    """Set ``FASTRTPS_DEFAULT_PROFILES_FILE`` in ``env`` (default ``os.environ``) to the packaged
    profile, before rclpy creates its participant.

    Returns:
        The profile path when it was set; None when ``env`` already names a profile file or an
        RMW implementation other than Fast DDS (left untouched).
    """
    env = os.environ if env is None else env
    if any(env.get(name) for name in PROFILE_VARIABLES):
        return None
    if env.get("RMW_IMPLEMENTATION", FAST_DDS_RMW) != FAST_DDS_RMW:
        return None
    if not LARGE_DATA_PROFILE.is_file():
        logger.warning("the Fast DDS profile %s is missing; large clouds will travel over fragmented UDP", LARGE_DATA_PROFILE)
        return None
    env[PROFILE_VARIABLES[0]] = str(LARGE_DATA_PROFILE)
    return LARGE_DATA_PROFILE
