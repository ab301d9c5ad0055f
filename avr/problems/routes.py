"""A route-classification family like paper 1's task (avr.vpr.task), with synthetic images.

K routes, G + 1 viewpoints (G = 8 r grid cells over a route of L frames) plus the terminal value,
the paper's actions a1..a6 (+-L/2, +-L/4, +-L/8) and K answer actions a7_c; the MOMDP is built by
`avr.vpr.task.build_momdp`, so every convention (forbidden moves, the `none` observation, costs)
is the real task's. Only the image model is synthetic: p(o | x, c) is a seeded softmax whose
sharpness varies along the route, so some viewpoints tell the routes apart and others do not.
"""
from __future__ import annotations

import numpy as np

from avr.pomdp.model import MOMDP
from avr.vpr.task import Costs, Grid, build_momdp


def route_image_model(num_routes: int, num_points: int, num_images: int,
                      seed: int = 0, sharpness: float = 3.0) -> np.ndarray:
    """[G + 1, K, O_img] p(o | viewpoint, route), rows summing to 1."""
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(num_points, num_routes, num_images))
    # informativeness along the route: 0 (all routes look alike) .. sharpness
    scale = sharpness * rng.uniform(0.0, 1.0, size=(num_points, 1, 1))
    z = np.exp(scale * logits)
    return z / z.sum(-1, keepdims=True)


def route_classification(num_routes: int = 3, refine: int = 1, num_images: int = 4,
                         route_length: int = 225, costs: Costs = Costs(),
                         discount: float = 0.95, seed: int = 0,
                         sharpness: float = 3.0) -> MOMDP:
    """The task MOMDP: X = 8 r + 2, Y = K, A = 6 + K, O = O_img + 1 (last = none)."""
    grid = Grid(route_length=route_length, refine=refine)
    image = route_image_model(num_routes, grid.num_points, num_images, seed, sharpness)
    return build_momdp(grid, image, costs, discount)
