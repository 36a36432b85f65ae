"""The built-in procedural driving world: maps, traffic, scenarios, privileged expert.

Independent of model code. Entry points: :func:`bevad.world.maps.make_map` (the lane graph,
:class:`bevad.world.lane_graph.RoadMap`), :class:`bevad.world.sim.World` (the episode loop),
:func:`bevad.world.scenarios.scenario_names`, :func:`bevad.world.routes.sample_instances` and
:func:`bevad.world.routes.data_scaling_splits`. The renderer, rig and collector live in
``render.py``, ``rig.py`` and ``collect.py``.
"""
