"""Settings of a whole process that uses reloc, for the start of a program.

faiss' bundled OpenMP runtime reads ``OMP_WAIT_POLICY`` once, when faiss is
imported. With the default (spinning) waits, a multi-threaded faiss search next to
other busy threads can take 50x longer; with ``OMP_WAIT_POLICY=PASSIVE`` idle
threads sleep. ``reloc.retrieval.index.use_default_threads`` reads the policy from the
environment and uses every core only when it is passive, else one thread.

The library never sets it itself (no import-time or process-wide side effects): a
program calls ``configure_process()`` before anything imports faiss -- the ``reloc``
entry point and the benchmarks do. Nothing here imports faiss. (The GIL switch
interval is left as Python sets it: shortening it won ~1 ms per query, inside the
run-to-run spread of bench_query.)
"""

from __future__ import annotations

import os
import sys
from collections.abc import MutableMapping

OMP_WAIT_POLICY_ENV = "OMP_WAIT_POLICY"


def configure_process(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` unless the environment already chose a policy.

    Returns None, or a warning for the caller to log when faiss was imported
    before and no policy was chosen: setting it now could not take effect, so it
    is left unset and faiss searches use one thread.
    """
    env = os.environ if environ is None else environ
    if env.get(OMP_WAIT_POLICY_ENV):
        return None
    if "faiss" in sys.modules:
        return (f"faiss was imported before {OMP_WAIT_POLICY_ENV}=PASSIVE could be set, so "
                f"faiss searches use one thread (set {OMP_WAIT_POLICY_ENV}=PASSIVE in the "
                "environment, or call reloc.core.process.configure_process() before importing "
                "faiss)")
    env[OMP_WAIT_POLICY_ENV] = "PASSIVE"
    return None
