"""The physics simulator: PyBullet plant, path-following control, multi-robot option execution.

pybullet is imported here, once, for the whole package: its module init prints a build-time
banner straight to the C-level output, which would land in ``amarl ... --json`` output and in
every user's terminal. Every module under ``amarl_sim.sim`` is imported after this file, so
their own ``import pybullet`` finds the module already loaded and prints nothing.
"""

from __future__ import annotations

from amarl_sim.util.quiet import quiet_c_output

with quiet_c_output(1, 2):
    import pybullet  # noqa: F401  (re-exported: ``from amarl_sim.sim import pybullet``)
