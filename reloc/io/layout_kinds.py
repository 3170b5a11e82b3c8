"""The names of the recording folder layouts, without importing the readers.

``reloc.io.layouts`` reads them (and scipy, through ``reloc.io.tum``); this module only names
them, so that the CLI can offer them as choices (``reloc synth --layout``) cheaply.
"""

from __future__ import annotations

LAYOUT_TUM, LAYOUT_7SCENES, LAYOUT_SCANNET = "tum", "7scenes", "scannet"
LAYOUTS: tuple[str, ...] = (LAYOUT_TUM, LAYOUT_7SCENES, LAYOUT_SCANNET)
