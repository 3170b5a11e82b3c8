"""``reloc serve``: the HTTP app (``app``, FastAPI, extra ``reloc[serve]``), the request
handler and its errors shared with the worker pool (``handler``), the thread or process
pool of localizers (``pool``) and a client for it (``client``)."""
