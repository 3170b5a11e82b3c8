"""schemathesis hooks for tests/test_serve.py's run against ``reloc serve``
(``SCHEMATHESIS_HOOKS`` names this file): the images it sends.

The document says an image is a PNG or JPEG file; that it must also be of the size of the
server's camera is beyond a schema. So the request bodies and the form's ``image`` field
are drawn from the real frames of the map's recording (``RELOC_TEST_FRAMES``: a folder of
PNGs), as PNG or JPEG: every schema-valid request is a real query, answered 200 with a
``Localization`` that the ``response_schema_conformance`` check compares with the
document. (Images of the wrong size or not images at all are test_serve.py's own cases.)
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import schemathesis
from hypothesis import strategies as st

_paths = sorted(Path(os.environ["RELOC_TEST_FRAMES"]).glob("*.png"))[:3]
_png = [p.read_bytes() for p in _paths]
_jpeg = [cv2.imencode(".jpg", cv2.imread(str(p)))[1].tobytes() for p in _paths]

schemathesis.openapi.media_type("image/png", st.sampled_from(_png))
schemathesis.openapi.media_type("image/jpeg", st.sampled_from(_jpeg))
