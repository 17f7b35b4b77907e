"""Subcommands of ``teto``: each module defines ``register(subparsers)``."""
