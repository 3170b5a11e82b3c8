"""Building maps from recordings: frame selection, parallel extraction (worker
processes or Dask), the retrieval index and the atomic write of the map file or of a
map set's shards (``builder``), and the check that a map's poses, camera and depths
agree before it is written (``posecheck``)."""
