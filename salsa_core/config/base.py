"""The base class of every typed config section."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict


class Section(BaseModel):
    """A config section: unknown keys are refused, every assignment is validated.

    Every field carries its unit in its name (``_m``, ``_deg``, ``_s``) or description.
    """

    model_config = ConfigDict(extra="forbid", validate_assignment=True, validate_default=True)
