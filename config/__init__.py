"""Shipped configuration, as package data: ``default.toml`` and the robot profiles in
``robots/``. Found with :mod:`headsync.core.resources`, never through a repository path."""
