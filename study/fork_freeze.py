"""Imported last by the trial fork server (:func:`study.trial_process.context`): moves every
object the preloaded imports made into the garbage collector's permanent generation.

Every process forked from that server — a trial's, a session viewer's — shares those objects'
pages with it until a page is written. A full collection in a child writes the header of every
object it visits, so without this each child soon held its own copy of most of the imports
(docs/performance.md, ``serve_pss_mb``). Frozen objects are never visited; what a child makes
itself is collected as usual.
"""

import gc

gc.freeze()
