"""Unbalanced entropic optimal transport between depth measures (grid and cloud solvers)."""

from geoservo.transport.cloud import CloudTransport, sinkhorn
from geoservo.transport.grid import GridTransport, sinkhorn_grid

__all__ = [
    "CloudTransport",
    "GridTransport",
    "sinkhorn",
    "sinkhorn_grid",
]
