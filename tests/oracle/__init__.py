"""The numpy prediction pipeline of commit 0469354 (before the compiled kernels), frozen: the oracle
the compiled kernels are tested against, with the back-off halvings counted."""

from __future__ import annotations

from formation.control import Model as ProductModel
from tests.oracle.control import Model
from tests.oracle.geometry import Box, World


def oracle_model(model: ProductModel) -> Model:
    """The oracle's model of a product model: the same bounds, boxes, robot, safety and gains."""
    w = model.world
    boxes = tuple(Box(b.id, b.center, b.size, b.yaw) for b in w.obstacles)
    return Model(World(w.bounds, boxes, w.robot), model.safety, model.control)
