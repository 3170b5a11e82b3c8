"""Running builds and queries on a Dask cluster (extra ``reloc[distributed]``, imported
lazily): connecting, extraction tasks, and map shards queried by the workers that hold
them (``cluster``)."""
