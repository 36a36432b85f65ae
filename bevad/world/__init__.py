"""The built-in procedural driving world: maps, traffic, scenarios, privileged expert.

Independent of model code. Entry points: :func:`bevad.world.maps.make_map`,
:class:`bevad.world.sim.World`, :func:`bevad.world.scenarios.scenario_names`,
:func:`bevad.world.routes.sample_routes`.
"""
