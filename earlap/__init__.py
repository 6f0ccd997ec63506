"""What every package of the project uses, and nothing else: the one user-error type and the CLI's
handling of it (:mod:`earlap.errors`), atomic file writes (:mod:`earlap.atomic`), the shared
command-line layer and the stderr log handler (:mod:`earlap.cli`). The bottom layer: it imports
no other package of the project."""
