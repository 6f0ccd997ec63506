"""``edge``: the on-robot daemon and its tools."""

from earlap.cli import dispatch

COMMANDS = {
    "run": ("edge.commands.run", "run the on-robot daemon (no config: the synthetic demo)"),
    "plan": ("edge.commands.plan", "measure the detector and print the rate-scheduling analysis"),
    "receive": ("edge.commands.receive", "a minimal base-station receiver that acknowledges and stores reports"),
    "keys": ("edge.commands.keys", "write a CURVE key pair for the robot-base link"),
    "warmup": ("edge.commands.warmup", "compile every numba kernel into numba's cache (once, after installing)"),
}


def main(argv=None) -> int:
    return dispatch("edge", "EaRLaP on-robot runtime.", COMMANDS, argv)
