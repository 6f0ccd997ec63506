"""``edge-calib`` sub-commands (each provides ``add_arguments(parser)`` and ``run(args) -> int``)."""
