"""The ``polo`` command. Each module here adds its commands through ``register(tree)``."""
