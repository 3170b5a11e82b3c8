"""Reading recordings and images: TUM RGB-D sequences and trajectories (``tum``), the
7-Scenes / ScanNet / ICL-NUIM layouts (``layouts``), colour, gray and depth images
(``images``) and timestamps in file names (``names``). No map, no pipeline."""
