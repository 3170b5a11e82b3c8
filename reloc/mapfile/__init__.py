"""The HDF5 map file, its only owner (the one importer of h5py): the layout and its
reader and writer (``mapdb``: ``read_map``, ``write_map``, ``MapData``, ``map_info``),
and the checked, memory-mapped per-feature arrays (``maparrays``)."""
