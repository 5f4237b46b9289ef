"""fvla_drake: ForceVLA2 (force-aware VLA with hybrid force-position control) in Drake."""

__version__ = "0.1.0"
