"""The basics every other part uses, importing nothing else of reloc: the error
hierarchy (``errors``), camera models and presets (``camera``), pose, rotation and
two-view geometry (``geometry``), atomic folder writes (``fsutil``), stage timing
(``timing``), the process's thread budget (``threads``, ``workers``) and the optional
compiled inner loops (``kernels``)."""
