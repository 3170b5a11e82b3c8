"""The click layer of reloc, installed as ``reloc.cli``."""
