"""Built-in kinegait stage plugins, installed as ``kinegait.stages`` (one module per algorithm)."""
