"""The names of the retrieval index kinds, without importing faiss.

``reloc.retrieval.index`` implements the kinds; this module only names them, so that the CLI
can offer them as choices (``reloc build-map --index``) without loading faiss.

* ``ivf`` (default): ``faiss.IndexBinaryIVF``, approximate search of a few lists.
* ``flat``: exhaustive search of every map descriptor (as ``faiss.IndexBinaryFlat``).
  Maps written before the rename store it as ``"exact"``, which still loads.

The index kind is not the query's retrieval mode: ``--retrieval exact`` matches
every map frame in turn and uses no index at all.
"""

from __future__ import annotations

INDEX_KINDS: tuple[str, ...] = ("ivf", "flat")
DEFAULT_INDEX: str = "ivf"
# old name -> current name, for kinds stored in maps by earlier versions
INDEX_KIND_ALIASES: dict[str, str] = {"exact": "flat"}


def canonical_index_kind(kind: str) -> str:
    """The current name of an index kind (``"exact"`` -> ``"flat"``); others unchanged."""
    return INDEX_KIND_ALIASES.get(kind, kind)
