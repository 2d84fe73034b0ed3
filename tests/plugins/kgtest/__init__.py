"""A tiny third-party plugin package for kinegait tests (discovered through entry points)."""
