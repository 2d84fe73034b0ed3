"""Numpy helpers shared by several built-in plugins (no plugin classes here)."""
