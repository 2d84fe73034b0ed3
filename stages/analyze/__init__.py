"""Built-in `analyze` stage plugins."""
