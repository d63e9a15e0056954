"""Identification, controller tuning and the ``robotau`` command line, built on ``robotau_jax``."""
