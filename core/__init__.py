"""The core vocabulary every layer of headsync shares, and that imports nothing else of it.

Errors and their exit codes, the rates and units, the joint names, the robot profile schema
(with the TOML machinery that reads it), the head-driver protocol and the safety envelope.
The bus layer (``headsync.firmware_bridge``), the controller, the simulation and training
all build on these; see ``docs/design.md`` for the layering rules.
"""
