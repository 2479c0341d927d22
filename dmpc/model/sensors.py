"""What a building's sensors read, on the thermal network of ``physics``: each measured signal of the
scenario's ``[measurement]`` table as a weighted sum of node temperatures. The plant measures its
state through these weights and each zone's estimator expects its measurements through the same
ones, so the two cannot disagree on what a signal means.

- ``air_temperature_K``: the room-air node.
- ``slab_surface_temperature_K``: the floor surface node of the room's slab (a floor sensor).
- ``operative_temperature_K``: the mean of the air and the mean radiant temperature, the latter the
  area-weighted mean of the room's surfaces (facade, window, floor, ceiling, and the faces of its
  inner walls), as a globe thermometer at low air speed reads it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .physics import BuildingPhysics, air_node


def signal_weights(physics: BuildingPhysics, room_id: str, signal: str) -> dict[str, float]:
    """Node name -> weight of ``signal`` in ``room_id`` (the weights sum to one)."""
    if signal == "air_temperature_K":
        return {air_node(room_id): 1.0}
    if signal == "slab_surface_temperature_K":
        return {physics.slab_node(room_id, "floor"): 1.0}
    if signal == "operative_temperature_K":
        sc = physics.scenario
        room = sc.room(room_id)
        surfaces = [(physics.slab_node(room_id, "floor"), room.floor_area_m2), (physics.slab_node(room_id, "ceiling"), room.floor_area_m2)]
        if physics.has_facade(room_id):
            surfaces.append((physics.ext_wall_node(room_id, "in"), room.external_wall_area_m2))
        if physics.has_window(room_id):
            surfaces.append((f"{room_id}.window", room.window.area_m2))
        for i in sc.couplings_of(room_id):
            nodes = physics.wall_nodes(i)
            face = nodes[0] if sc.couplings[i].rooms[0] == room_id else nodes[-1]
            surfaces.append((face.name, sc.couplings[i].wall_area_m2))
        total = sum(area for _, area in surfaces)
        weights = {air_node(room_id): 0.5}
        for node, area in surfaces:
            weights[node] = weights.get(node, 0.0) + 0.5 * area / total
        return weights
    raise ValueError(f"unknown measured signal {signal!r}; [measurement] signals can be air_temperature_K, slab_surface_temperature_K, operative_temperature_K")


def measurement_matrix(physics: BuildingPhysics, measured: Sequence[tuple[str, str]], node_names: Sequence[str]) -> np.ndarray:
    """(len(measured), len(node_names)): row i reads signal ``measured[i] = (room, signal)`` from a
    state over ``node_names`` (a zone's or the building's)."""
    column = {name: j for j, name in enumerate(node_names)}
    H = np.zeros((len(measured), len(node_names)))
    for i, (room_id, signal) in enumerate(measured):
        for node, weight in signal_weights(physics, room_id, signal).items():
            H[i, column[node]] = weight
    return H
