"""CURVE key layout and ZAP set-up shared by the coordinator and the workers (docs/distributed.md).

A key directory made by ``phalanx keys DIR``::

    DIR/server.key          the coordinator's public key (every worker needs it)
    DIR/server.key_secret   the coordinator's key pair (the coordinator only)
    DIR/clients/NAME.key    public keys of the workers allowed in (the ZAP allow-list)
    DIR/NAME.key_secret     a worker's key pair (default NAME: worker)

CURVE encrypts, but on its own it admits any client that knows the server's
public key; the ZAP authenticator on the coordinator's context is what refuses
keys not in ``DIR/clients``.  Every message of an admitted connection carries
its client's public key as the ``User-Id`` property (pyzmq's
``Authenticator.curve_user_id``: the key in z85), which the coordinator binds
a worker to (``client_names`` names the key files for logs).
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import zmq

from common.errors import ServiceError

SERVER = "server"
DEFAULT_CLIENT = "worker"
CLIENTS = "clients"


def check_curve_support() -> None:
    """Refuse to run CURVE on a libzmq that cannot do it safely."""
    if zmq.zmq_version_info() < (4, 3, 3):
        raise ServiceError(f"CURVE authentication needs libzmq >= 4.3.3, this pyzmq has "
                           f"{zmq.zmq_version()} (upgrade pyzmq)")
    if not zmq.has("curve"):
        raise ServiceError("CURVE authentication needs libzmq built with CURVE (libsodium); this one is not")


def _certificate(public: bytes, secret: bytes | None = None) -> bytes:
    """A certificate in the layout ``zmq.auth.load_certificate`` reads."""
    kind = "Secret" if secret else "Public"
    lines = [f"#   ZeroMQ CURVE {kind} Certificate (phalanx keys)", "", "metadata", "curve",
             f'    public-key = "{public.decode()}"']
    if secret:
        lines.append(f'    secret-key = "{secret.decode()}"')
    return ("\n".join(lines) + "\n").encode()


def _write_pair(public_path: Path, secret_path: Path) -> list[Path]:
    from common.atomic import atomic_write_bytes

    public, secret = zmq.curve_keypair()
    # the secret is 0600 from its first byte: readable by others, it admits them
    atomic_write_bytes(secret_path, _certificate(public, secret), mode=0o600)
    atomic_write_bytes(public_path, _certificate(public))
    return [public_path, secret_path]


def make_keys(key_dir: str | Path, client: str = DEFAULT_CLIENT) -> list[Path]:
    """Create the server key pair (if missing) and one client key pair; returns the files written."""
    check_curve_support()
    d = Path(key_dir)
    (d / CLIENTS).mkdir(parents=True, exist_ok=True)
    if (d / f"{client}.key_secret").exists() or (d / CLIENTS / f"{client}.key").exists():
        raise FileExistsError(f"{d}: client keys {client!r} already exist; choose another name")
    written: list[Path] = []
    if not (d / f"{SERVER}.key_secret").exists():
        written += _write_pair(d / f"{SERVER}.key", d / f"{SERVER}.key_secret")
    written += _write_pair(d / CLIENTS / f"{client}.key", d / f"{client}.key_secret")
    return written


def _load(path: Path) -> tuple[bytes, bytes | None]:
    import zmq.auth

    if not path.exists():
        raise FileNotFoundError(f"{path}: missing CURVE key (make keys with `phalanx keys DIR`)")
    return zmq.auth.load_certificate(str(path))


def client_names(key_dir: str | Path) -> dict[str, str]:
    """The allowed clients' CURVE User-Ids (the z85 public key pyzmq's authenticator
    gives a connection) mapped to their key files, ``clients/NAME.key``, for logs."""
    names = {}
    for path in sorted((Path(key_dir) / CLIENTS).glob("*.key")):
        try:
            public, _ = _load(path)
        except (OSError, ValueError):
            continue  # the authenticator reports what it cannot read
        names[public.decode("ascii", "replace")] = f"{CLIENTS}/{path.name}"
    return names


class _ZapLog:
    """pyzmq's authenticator logs refusals at debug level; a refusal is news, so say it."""

    def __init__(self, log: Callable[[str], None], allowed_dir: Path):
        self._log = log
        self._dir = allowed_dir

    def debug(self, fmt: str, *args) -> None:
        text = fmt % args if args else fmt
        if text.startswith("DENIED"):
            self._log(f"CURVE: refused a client: {text} (its public key is not in {self._dir})")

    info = debug

    def warning(self, fmt: str, *args) -> None:
        self._log("CURVE: " + (fmt % args if args else fmt))

    error = exception = critical = warning


def secure_server(sock: zmq.Socket, key_dir: str | Path, log: Callable[[str], None]):
    """Make ``sock`` a CURVE server and start a ZAP authenticator for it; returns the authenticator."""
    from zmq.auth.thread import ThreadAuthenticator

    check_curve_support()
    d = Path(key_dir)
    public, secret = _load(d / f"{SERVER}.key_secret")
    if secret is None:
        raise ValueError(f"{d / SERVER}.key_secret: holds no secret key")
    allowed = d / CLIENTS
    if not allowed.is_dir() or not any(allowed.glob("*.key")):
        raise FileNotFoundError(f"{allowed}: no client public keys, so no worker could join")
    auth = ThreadAuthenticator(sock.context, log=_ZapLog(log, allowed))
    auth.start()
    auth.configure_curve(domain="*", location=str(allowed))
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_server = True
    return auth


def secure_client(sock: zmq.Socket, key_dir: str | Path, client: str = DEFAULT_CLIENT) -> None:
    """Make ``sock`` a CURVE client of the coordinator whose public key is in ``key_dir``."""
    check_curve_support()
    d = Path(key_dir)
    server_public, _ = _load(d / f"{SERVER}.key")
    public, secret = _load(d / f"{client}.key_secret")
    if secret is None:
        raise ValueError(f"{d / client}.key_secret: holds no secret key")
    sock.curve_secretkey = secret
    sock.curve_publickey = public
    sock.curve_serverkey = server_public
