"""lowdim's solver: skeletons, BVH, kinematics and the low-dimensional motion optimization."""

from solver.bvh import BVHError, BVHLimits, format_bvh, parse_bvh, read_bvh, write_bvh
from solver.motion import Motion
from solver.optimizer import (
    MinimizeResult,
    OptimizerOptions,
    Progress,
    Status,
    WarmStart,
    minimize,
)
from solver.skeleton import EndSite, Skeleton

__all__ = [
    "BVHError",
    "BVHLimits",
    "EndSite",
    "MinimizeResult",
    "Motion",
    "OptimizerOptions",
    "Progress",
    "Skeleton",
    "Status",
    "WarmStart",
    "format_bvh",
    "minimize",
    "parse_bvh",
    "read_bvh",
    "write_bvh",
]
