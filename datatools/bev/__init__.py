"""Privileged bird's-eye-view rasters in a schema layout, and their segmentation form."""
from .rasterize import (BevHistory, BevRasterizer, rasterize_bev, ego_to_pixel, pixel_to_ego, world_to_pixel,
                        world_to_pixel_affine, draw_route_mask)
from .segmentation import from_segmentation, to_segmentation
from .static_map import StaticMap, static_map_for
