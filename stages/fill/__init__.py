"""Built-in `fill` stage plugins."""
