"""Built-in `source` stage plugins."""
