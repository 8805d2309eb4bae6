"""Control sets U(x, t) ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid, and the bound engines."""

from .control_set import ControlSet as ControlSet
from .control_set import control_set as control_set
from .nn import crown as crown
from .nn import ibp as ibp
from .range import RangeBounds as RangeBounds

__all__ = ["ControlSet", "control_set", "crown", "ibp", "RangeBounds"]
