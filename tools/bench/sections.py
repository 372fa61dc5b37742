"""The sections of ``twip bench``, in the order :func:`tools.bench.suite.run_all` runs them (a module
of its own: ``twip``'s parser lists them without importing what they measure)."""

SECTIONS = ("step", "tick", "alloc", "plant", "lockstep", "realtime")
