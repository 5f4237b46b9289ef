"""Plumbing shared by the package's commands: atomic file writes (`utils.atomic`), one writer per output folder (`utils.lock`)."""
