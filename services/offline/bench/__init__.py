"""Benchmarks behind ``freecap bench NAME``: one module each with ``register(subparsers)``."""
