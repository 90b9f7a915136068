"""Settings fields with their help text, and their checks. The tasks' settings dataclasses
that training exposes as config keys (``reshil train --help`` lists each field as
``SECTION.NAME``) carry their docs this way, with no import of reshil."""

from __future__ import annotations

import dataclasses

import numpy as np


def setting(default, doc: str):
    """A dataclass field whose ``metadata["doc"]`` is ``doc``."""
    return dataclasses.field(default=default, metadata={"doc": doc})


def check_finite_non_negative(settings) -> None:
    """Every value of a settings dataclass (each item of a range) finite and >= 0: the
    distances, forces, gains, noise levels and counts these settings hold."""
    for field in dataclasses.fields(settings):
        for value in np.atleast_1d(getattr(settings, field.name)):
            if not np.isfinite(value) or value < 0:
                raise ValueError(f"{field.name} must be finite and >= 0, got "
                                 f"{getattr(settings, field.name)!r}")
