"""Imported by the trial fork server (:data:`study.trial_process.PRELOAD`) to load the fused
C library once (building it on the machine's first run).

Trial processes fork from that server and inherit the loaded library, so a trial's process does
not run the C compiler twice to find its cached build (``policies.diffusion.engine`` keys the
cache by the compiler's version and target) — time and, for a moment, the compiler's memory,
per trial.
"""

from policies.diffusion.engine import load_kernels

load_kernels()
