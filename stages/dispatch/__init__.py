"""Built-in `dispatch` stage plugins."""
