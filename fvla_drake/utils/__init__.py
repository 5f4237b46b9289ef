"""Plumbing shared by the package's commands: atomic file writes (`fvla_drake.utils.atomic`)."""
