"""The subcommands of ``hil``, one module each (listed in hil/cli.py).

Each exposes ``add_parser(subparsers)``, which registers the subcommand and sets ``func``.
"""
