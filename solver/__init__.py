"""lowdim's solver: skeletons, BVH, kinematics and the low-dimensional motion optimization."""

from solver.asf import ASFError, parse_amc, parse_asf, read_asf_amc
from solver.bvh import BVHError, BVHLimits, format_bvh, parse_bvh, read_bvh, write_bvh
from solver.deepmimic import DeepMimicError, read_deepmimic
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
    "ASFError",
    "BVHError",
    "BVHLimits",
    "DeepMimicError",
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
    "parse_amc",
    "parse_asf",
    "parse_bvh",
    "read_asf_amc",
    "read_bvh",
    "read_deepmimic",
    "write_bvh",
]
