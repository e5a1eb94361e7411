"""The Dynamixel bridge: X-series control tables, Protocol 2.0, an emulator on a virtual bus,
and the driver that runs a real (or virtual) head through the unmodified dynamixel_sdk."""
