"""``edge keys --out DIR --name NAME``: a CURVE key pair for the link between robot and base.

Writes ``DIR/NAME.key`` (the public key: copy it to the other side) and ``DIR/NAME.key_secret``
(the secret key, mode 0600: it never leaves this machine), in ZeroMQ's certificate format, and
never overwrites an existing key (:mod:`edge.linkauth`). Run it once on the base (``--name base``)
and once per robot (``--name`` = the robot's id, as in its reports): the base's
``edge receive --key base.key_secret --allow DIR`` takes the robots' ``.key`` files from DIR, and
each robot's daemon.yaml names its own secret file and the base's public file under
``transport.curve``.
"""

from __future__ import annotations


def add_arguments(p) -> None:
    p.add_argument("--out", required=True, metavar="DIR", help="folder for the two key files (created if absent)")
    p.add_argument("--name", required=True,
                   help="key name: the robot's id (its reports' robot_id), or e.g. 'base' for the base station")


def run(args) -> int:
    from edge.linkauth import write_keypair

    public, secret = write_keypair(args.out, args.name)
    print(f"public key {public} (give it to the other side)")
    print(f"secret key {secret} (mode 0600: keep it on this machine)")
    return 0
