"""Maps: occupancy grids and everything that reads, writes, moves or draws them.

- :mod:`~remmerg.maps.grid`: ``OccupancyGrid`` (log-odds on a ``Lattice``), tri-state
  view, warping.
- :mod:`~remmerg.maps.transform`: ``Rigid2D``, the 2-D rigid transforms between map frames.
- :mod:`~remmerg.maps.mapio`: ROS map_server files (YAML + PGM / PNG), Nav2 semantics.
- :mod:`~remmerg.maps.pnm`: the PGM / PPM reader and writer ``mapio`` uses.
- :mod:`~remmerg.maps.render`: global maps drawn from a hypothesis tree's poses.
"""
