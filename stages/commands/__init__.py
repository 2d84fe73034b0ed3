"""CLI command plugins (entry-point group ``kinegait.commands``): each module has ``register(app)``."""
