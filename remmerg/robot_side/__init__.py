"""The robot side: what a robot runs to build its local map, and a simulator of it.

- :mod:`~remmerg.robot_side.mapping`: the modified binary Bayes filter (thesis 4.3).
- :mod:`~remmerg.robot_side.world`: simulated worlds (from a map, or generated
  buildings): walls, clearance, ray casting, start poses.
- :mod:`~remmerg.robot_side.sim`: simulated robots (body, odometry, sensors, mapping).
- :mod:`~remmerg.robot_side.explorer`: Roomba-like exploration.
- :mod:`~remmerg.robot_side.glyphs`: ArUco ceiling-glyph localization.
"""
