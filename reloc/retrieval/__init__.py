"""Which mapped frames a query sees: the binary descriptor index over the map's
features (``index``, kinds in ``index_kinds``), the ratio-tested votes and the
candidates' ratio-tested Hamming matches (``matching``)."""
