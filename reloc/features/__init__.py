"""ORB features: the grid detector and descriptors with the map's settings
(``orb``: ``OrbConfig``, ``extract``), and the per-frame work of a map build
(``frames``: features, depth and 3D points of one recorded frame, cheap to import in a
worker process)."""
