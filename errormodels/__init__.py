"""Error sources of `margin`: one module per source, all behind `errormodels.base.ErrorSource`.

Importing this package registers every source type (see `source_types()`).
"""

from . import (  # noqa: F401,E402  (registers registration, image_distortion)  # noqa: F401
    distortion,
    generic,  # noqa: F401  (registers gaussian, uniform)
    navigation,
    registration,
    robot,
    segmentation,
)
from .base import ErrorSource, PointTerm, SourceContext, source_types

__all__ = ["ErrorSource", "PointTerm", "SourceContext", "source_types"]
