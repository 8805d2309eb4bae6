"""The comparison with set-based verification: BRT volumes of rovercore's HJ method against
box bounds and the immrax peer on the rover's NN controller."""

from .case import METHODS, PUBLISHED, SetComparisonConfig, quick, run, table_rows

__all__ = ["SetComparisonConfig", "run", "quick", "PUBLISHED", "METHODS", "table_rows"]
