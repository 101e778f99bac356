"""Replaying trained policies: safety metrics (``evaluate``), videos (``render``), and evaluation across
task variants (``generalisation``)."""
