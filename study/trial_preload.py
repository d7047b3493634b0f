"""Imported by the trial fork server (:data:`study.trial_process.PRELOAD`) to load the C
libraries once (building them on the machine's first run): the diffusion engine's and the
intersection simulator's.

Trial processes fork from that server and inherit the loaded libraries, so a trial's process
does not run the C compiler to find its cached builds (:mod:`core.cbuild` keys the cache by the
compiler's version and target, which costs a compiler run and, for a moment, its memory).
"""

from policies.diffusion.engine import load_kernels
from sim.intersection.kernels import load_library

load_kernels()
load_library()
