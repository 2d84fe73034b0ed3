"""Built-in `detect` stage plugins."""
