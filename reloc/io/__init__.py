"""Reading recordings and images: TUM RGB-D sequences and trajectories (``tum``), the
7-Scenes / ScanNet / ICL-NUIM layouts (``layouts``), pose files posing a folder of any layout
(``posefiles``: TUM trajectories, names lists such as the 7-Scenes SfM pseudo ground truth),
colour, gray and depth images
(``images``) and timestamps in file names (``names``). No map, no pipeline."""
