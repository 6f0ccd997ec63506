"""Only known robots get in: CurveZMQ key files and the base's allow list.

Robot and base talk over ZeroMQ's CURVE mechanism (CurveZMQ: Curve25519 key exchange, every
message encrypted and authenticated with per-connection short-term keys, so a message captured
on the wire cannot be read, altered or replayed into another connection). Each side has a long-term
key pair:

* ``edge keys --out DIR --name NAME`` writes ``DIR/NAME.key`` (public: give it to the other side)
  and ``DIR/NAME.key_secret`` (secret: file mode 0600, stays on the machine), in ZeroMQ's
  certificate format (``zmq.auth.load_certificate`` reads them). Existing files are never
  overwritten; both are written to temporary files and renamed, so nothing is half-written.
* The base (``edge receive --key BASE.key_secret --allow ROBOTS_DIR``) accepts a connection only
  from a public key found in ``ROBOTS_DIR/*.key``; the file's name is the robot's id, and a
  report whose ``robot_id`` is not the id of the key it came with is refused (a known robot
  cannot report as another).
* The robot (``transport.curve`` in daemon.yaml) holds its own secret file and pins the base's
  public key: it talks to no server that lacks the matching secret key.

A secret key file that others can read, a file that is not a ZeroMQ certificate, an allow list
with no key in it: one line at start (:class:`~earlap.errors.UserError`). A connection refused at
the handshake (an unknown key, a plain-text client, replayed bytes) is counted by the receiver's
socket monitor and the authenticator (:class:`RobotAuthenticator`), never stored.
"""

from __future__ import annotations

import datetime
import os
import stat
import tempfile
from pathlib import Path

import zmq
import zmq.auth
from zmq.auth.thread import ThreadAuthenticator

from earlap.errors import UserError

__all__ = ["write_keypair", "load_secret", "load_public", "load_allowed", "RobotAuthenticator", "KEY_NAME_RE"]

KEY_NAME_RE = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"

_CERT = """#   ****  Generated on {when} by edge keys  ****
#   ZeroMQ CURVE {kind} Certificate
#   Exchange securely, or use a secure mechanism to verify the contents
#   of this file after exchange. Store public certificates in your home
#   directory, in the .curve subdirectory.

metadata
    name = "{name}"
curve
    public-key = "{public}"
{secret_line}"""


def _write_new(path: Path, text: str, mode: int) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "w", encoding="ascii") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.link(tmp, path)  # fails if path exists: never overwrite a key
    finally:
        os.unlink(tmp)


def write_keypair(out_dir, name: str) -> tuple[Path, Path]:
    """Write a new CURVE key pair ``NAME.key`` (0644) and ``NAME.key_secret`` (0600) into ``out_dir``."""
    import re

    if not re.fullmatch(KEY_NAME_RE, name):
        raise UserError(f"--name {name!r}: letters, digits, '_', '.', '-' (at most 64), e.g. the robot's id")
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {out}: cannot create it ({exc.strerror})") from None
    public, secret = out / f"{name}.key", out / f"{name}.key_secret"
    for p in (public, secret):
        if p.exists():
            raise UserError(f"{p} exists: keys are never overwritten; remove it first or choose another --name")
    pub, sec = zmq.curve_keypair()
    when = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    fields = dict(when=when, name=name, public=pub.decode("ascii"))
    try:
        _write_new(secret, _CERT.format(kind="**Secret**", secret_line=f'    secret-key = "{sec.decode("ascii")}"\n',
                                        **fields), 0o600)
        _write_new(public, _CERT.format(kind="Public", secret_line="", **fields), 0o644)
    except OSError as exc:
        secret.unlink(missing_ok=True)
        raise UserError(f"--out {out}: cannot write the keys ({exc.strerror})") from None
    return public, secret


def _load(path, what: str) -> tuple[bytes, bytes | None]:
    p = Path(path)
    if not p.is_file():
        raise UserError(f"{p}: no such {what} file")
    try:
        public, secret = zmq.auth.load_certificate(p)
    except (OSError, ValueError, KeyError, IndexError) as exc:
        raise UserError(f"{p}: not a ZeroMQ CURVE certificate ({exc}); write one with `edge keys`") from None
    if public is None or len(public) != 40:
        raise UserError(f"{p}: not a ZeroMQ CURVE certificate (no 40-character public-key); write one with `edge keys`")
    return public, secret


def load_secret(path) -> tuple[bytes, bytes]:
    """(public, secret) z85 keys of a secret key file; refused if group or others may read it."""
    p = Path(path)
    public, secret = _load(p, "secret key")
    if secret is None or len(secret) != 40:
        raise UserError(f"{p}: holds no secret-key (is it the public .key file? use NAME.key_secret)")
    mode = stat.S_IMODE(p.stat().st_mode)
    if mode & 0o077:
        raise UserError(f"{p}: secret key file has mode {mode:04o} (others can read it); chmod 600 {p}")
    return public, secret


def load_public(path) -> bytes:
    """The z85 public key of a certificate file (public or secret)."""
    return _load(path, "public key")[0]


def load_allowed(keys_dir) -> dict[bytes, str]:
    """{z85 public key: robot id} of every ``*.key`` in ``keys_dir`` (the id is the file's name)."""
    d = Path(keys_dir)
    if not d.is_dir():
        raise UserError(f"--allow {d}: no such directory (put each robot's NAME.key there)")
    allowed: dict[bytes, str] = {}
    for p in sorted(d.glob("*.key")):
        key = load_public(p)
        if key in allowed:
            raise UserError(f"--allow {d}: {p.name} holds the same key as {allowed[key]}.key")
        allowed[key] = p.stem
    if not allowed:
        raise UserError(f"--allow {d}: no robot key (*.key) in it; copy each robot's public NAME.key there")
    return allowed


class RobotAuthenticator(ThreadAuthenticator):
    """ZAP handler of the base: CURVE clients whose public key is in ``allowed`` get in, with
    their robot id as the connection's User-Id; others are refused and counted."""

    def __init__(self, context: zmq.Context, allowed: dict[bytes, str]):
        super().__init__(context)
        self.allowed = dict(allowed)
        self.refused = 0
        self.accepted = 0
        self.configure_curve_callback("*", self)

    def callback(self, domain, key: bytes) -> bool:  # the credentials provider (z85 key)
        ok = key in self.allowed
        if ok:
            self.accepted += 1
        else:
            self.refused += 1
            self.log.warning("receiver: refused a connection with an unknown robot key %s", key.decode("ascii", "replace"))
        return ok

    def curve_user_id(self, client_public_key: bytes) -> str:
        from zmq.utils import z85

        return self.allowed.get(z85.encode(client_public_key), "unknown")
