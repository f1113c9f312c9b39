"""Evaluation metrics in the paper's terms (Results, Table I): volumetric IoU, Chamfer
distance (mm), SSIM, bending and twisting angles, over the sensor-covered centre region
and the full body. Pure numpy/scipy; importable without the runtime.
"""

from tactoflow.metrics.angles import (
    angle_error,
    bending_angle,
    centreline,
    end_directions,
    long_axis,
    twist_angle,
)
from tactoflow.metrics.chamfer import (
    chamfer_directions,
    chamfer_distance,
    chamfer_distance_pytorch3d,
    nearest_distances,
)
from tactoflow.metrics.regions import BallRegion, BoxRegion, Region, region_mask
from tactoflow.metrics.report import summarise, table_one_markdown
from tactoflow.metrics.ssim import ssim, ssim_map
from tactoflow.metrics.voxels import (
    DEFAULT_VOXEL_SIZE,
    VoxelGrid,
    gaussian_density,
    gaussian_occupancy,
    mesh_occupancy,
    occupancy,
    occupancy_iou,
    point_occupancy,
    volumetric_iou,
)

__all__ = [
    "BallRegion", "BoxRegion", "DEFAULT_VOXEL_SIZE", "Region", "VoxelGrid", "angle_error",
    "bending_angle", "centreline", "chamfer_directions", "chamfer_distance",
    "chamfer_distance_pytorch3d", "end_directions", "gaussian_density", "gaussian_occupancy",
    "long_axis", "mesh_occupancy", "nearest_distances", "occupancy", "occupancy_iou",
    "point_occupancy", "region_mask", "ssim", "ssim_map", "summarise", "table_one_markdown",
    "twist_angle", "volumetric_iou",
]
