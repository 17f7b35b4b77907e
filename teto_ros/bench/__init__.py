"""Benchmarks behind ``teto bench NAME --json``.

Each module here defines ``register(subparsers)`` for one ``teto bench`` target and
prints one JSON object.
"""
