"""Control sets U(x, t) ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid."""

from .control_set import ControlSet, control_set

__all__ = ["ControlSet", "control_set"]
