"""Replaying trained policies: safety metrics (``evaluate``), videos (``render``), evaluation across task
variants (``generalisation``), and runs read back and counted for the figures and tables (``run_groups``)."""
