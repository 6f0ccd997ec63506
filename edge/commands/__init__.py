"""``edge`` sub-commands: one module each, named in edge/cli.py COMMANDS (add_arguments + run)."""
