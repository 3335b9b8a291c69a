"""Built-in configs; ``paper.toml`` is the default. Copy one to start your own."""
