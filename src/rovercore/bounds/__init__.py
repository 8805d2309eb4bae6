"""Control sets U(x, t) ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid."""

from .control_set import ControlSet, control_set
from .nn import crown, ibp

__all__ = ["ControlSet", "control_set", "crown", "ibp"]
