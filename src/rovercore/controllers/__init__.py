"""Fixed controllers u = pi(x_hat): the protocol every controller provides (``Controller``),
analytic laws, tables on a grid and feed-forward networks, with their bound settings."""

from .analytic import AnalyticController as AnalyticController
from .base import Controller as Controller
from .mlp import MLPController as MLPController
from .mlp import NetworkBounds as NetworkBounds
from .tabulated import TableBounds as TableBounds
from .tabulated import TabulatedController as TabulatedController

__all__ = ["Controller", "AnalyticController", "TabulatedController", "MLPController", "NetworkBounds",
           "TableBounds"]
