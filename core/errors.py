"""Errors that map onto the CLI's exit codes (docs/design.md: 2 = bad input/config, 1 = runtime)."""


class InputError(ValueError):
    """Bad input from the user: a file, a key or a value. The CLI exits 2 with the message."""


class RuntimeFailure(RuntimeError):
    """A failure while running (hardware, device, model). The CLI exits 1 with the message."""
