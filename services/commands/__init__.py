"""Subcommands of the ``freecap`` CLI, one module each with ``register(subparsers)``."""
