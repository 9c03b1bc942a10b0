"""Subcommands of ``drs``. Each module here defines ``register(subparsers)`` that adds its
subcommands; a subcommand's handler takes the parsed ``argparse.Namespace`` and returns an exit
code. Modules are discovered automatically, so a new command is a new module."""
