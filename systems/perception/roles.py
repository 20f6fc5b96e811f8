"""Swapping a geometry's perception role in a context (a new colour or label per rollout)."""

from pydrake.geometry import PerceptionProperties, Role, RoleAssign, SceneGraph


def replace_perception(
    scene_graph: SceneGraph, context, source_id, geometry_id, properties: PerceptionProperties
) -> None:
    """Gives ``geometry_id`` the perception ``properties`` in the SceneGraph's ``context``.

    Perception roles cannot be replaced in place: the old one is removed, the new assigned."""
    scene_graph.RemoveRole(context, source_id, geometry_id, Role.kPerception)
    scene_graph.AssignRole(context, source_id, geometry_id, properties, RoleAssign.kNew)


__all__ = ["replace_perception"]
