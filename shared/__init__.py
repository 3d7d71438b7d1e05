"""deictic's shared package: code that more than one service needs.

Importing this package (or its geometry, lattice, heightmap and task modules)
never imports torch, so the thin robot client can depend on it. The learning
code lives in :mod:`shared.learning`, which does.
"""

__version__ = "0.1.0"
