"""Placeholder: this subsystem's subcommands are being written (see COMMAND_MODULES in facescan/cli.py)."""


def register(tree):
    """Adds no subcommand yet."""
