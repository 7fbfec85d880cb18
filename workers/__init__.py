"""Numerics of paampc: systems, the parametric OCP, sensitivities and the shard task.

Nothing here knows HTTP or SQL; ``services`` and ``api`` build on this package.
"""

__version__ = "0.1.0"
