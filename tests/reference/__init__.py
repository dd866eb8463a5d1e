"""Frozen reference outputs of forcediff (see README.md beside this file)."""
