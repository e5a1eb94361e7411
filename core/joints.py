"""Joint names and servo models: the order (pan, tilt, roll) is used for every 3-vector of
joint angles, velocities and targets, from the mapper to the bus."""

JOINT_ORDER = ("pan", "tilt", "roll")
SERVO_MODELS = ("XL330-M288", "XL430-W250", "XM430-W350")
