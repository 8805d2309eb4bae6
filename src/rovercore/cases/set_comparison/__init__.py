"""The comparison with set-based verification: BRT volumes of rovercore's HJ method against
box bounds and the immrax peer on the rover's NN controller (the paper's Appendix A)."""

from .case import SetComparisonConfig as SetComparisonConfig
from .case import quick as quick
from .case import run as run
from .result import METHODS as METHODS
from .result import PUBLISHED as PUBLISHED
from .result import SetComparisonResult as SetComparisonResult
from .result import table_rows as table_rows

__all__ = ["SetComparisonConfig", "SetComparisonResult", "run", "quick", "PUBLISHED", "METHODS", "table_rows"]
