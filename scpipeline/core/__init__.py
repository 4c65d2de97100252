"""The kinematic core: pure numpy, batched over episodes, no I/O.

Modules are imported, not names: ``from scpipeline.core import visibility``.
"""
