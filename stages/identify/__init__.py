"""Built-in `identify` stage plugins."""
