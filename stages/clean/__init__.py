"""Built-in `clean` stage plugins."""
