"""Imported last by the trial fork server (:func:`study.trial_process.context`): freezes the
heap the preloaded imports made (:func:`policies.realtime.freeze_heap`).

Every process forked from that server — a trial's, a session viewer's — shares those objects'
pages with it until a page is written. A full collection in a child writes the header of every
object it visits, so without this each child soon held its own copy of much of the imports
(docs/history.md, "The live loop"). Frozen objects are never visited; what a child makes itself
is collected as usual.
"""

from policies.realtime import freeze_heap

freeze_heap()
