"""The bottom layer: what every other package (sim, policies, study, app) may import.

:mod:`core.kinds` holds the names of the kinds every layer talks about (copilots, seedings,
clocks), each defined once; :mod:`core.settings` reads every
``DISCO_*`` environment variable; :mod:`core.hashing` defines the content hashes provenance
records store. None of them imports anything heavy.
"""
