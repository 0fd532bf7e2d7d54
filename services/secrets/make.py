"""`koi secrets DIR [--force]`: the lab's secrets, made once on the lab server.

Writes, every file 0600 (the directories 0700):
- `DIR/credentials.json`: `{"<identity>": {"user": "<identity>", "password": "<128-bit random,
  base64url>"}}` for router, tracker, sim, guidance, policy, radio, record, task, trainer,
  replay, viewer;
- `DIR/only/<identity>.json`: that identity's entry alone (what its container mounts as its
  credentials file);
- `DIR/usrpwd.txt`: the router's dictionary, `user:password` lines;
- `DIR/radio.key`: 32 random bytes, the radio link's HMAC key (`koi radio --key`);
- `DIR/tls/ca.pem` (and `ca.key`): a CA for the lab; `DIR/tls/<identity>.pem` and `.key`: a
  certificate per identity signed by it (common name the identity; the router's also names
  localhost, 127.0.0.1 and `router`, the compose service), ECDSA P-256, valid ten years.

It refuses to write into a directory that already holds any of them unless `--force`.
"""

from __future__ import annotations

import argparse
import base64
import datetime
import ipaddress
import json
import os
import secrets
import sys
from pathlib import Path

from koi.services.helpfmt import HelpFormatter
from koi.services.secrets.identities import IDENTITIES

PASSWORD_BYTES = 16  # 128 bits
RADIO_KEY_BYTES = 32
ROUTER_NAMES = ("router", "localhost")
VALID_DAYS = 3650


def password() -> str:
    return base64.urlsafe_b64encode(secrets.token_bytes(PASSWORD_BYTES)).rstrip(b"=").decode()


def _write(path: Path, data: bytes) -> None:
    """Write a file readable by its owner only (created 0600: never readable by others, not even briefly)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, 0o600)


def _tls(directory: Path) -> None:
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    now = datetime.datetime.now(datetime.timezone.utc)
    until = now + datetime.timedelta(days=VALID_DAYS)

    def pem_key(k) -> bytes:
        return k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "koi lab CA")])
    ca = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name).public_key(ca_key.public_key())
          .serial_number(x509.random_serial_number()).not_valid_before(now).not_valid_after(until)
          .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
          .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                       key_encipherment=False, data_encipherment=False, key_agreement=False,
                                       encipher_only=False, decipher_only=False), critical=True)
          .sign(ca_key, hashes.SHA256()))
    _write(directory / "ca.pem", ca.public_bytes(serialization.Encoding.PEM))
    _write(directory / "ca.key", pem_key(ca_key))
    for name in IDENTITIES:
        key = ec.generate_private_key(ec.SECP256R1())
        alt = [x509.DNSName(name)]
        if name == "router":
            alt = [x509.DNSName(n) for n in ROUTER_NAMES] + [x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]
        cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
                .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
                .not_valid_before(now).not_valid_after(until)
                .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
                .add_extension(x509.SubjectAlternativeName(alt), critical=False)
                .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                               critical=False)
                .sign(ca_key, hashes.SHA256()))
        _write(directory / f"{name}.pem", cert.public_bytes(serialization.Encoding.PEM))
        _write(directory / f"{name}.key", pem_key(key))


def make(directory: Path, force: bool = False) -> None:
    """Write the lab's secrets into `directory` (created); FileExistsError if any is there and not `force`."""
    directory = Path(directory)
    names = ["credentials.json", "only", "usrpwd.txt", "radio.key", "tls"]
    there = [n for n in names if (directory / n).exists()]
    if there and not force:
        raise FileExistsError(f"{directory} already holds {', '.join(there)} (--force overwrites them)")
    directory.mkdir(parents=True, exist_ok=True, mode=0o700)
    (directory / "tls").mkdir(exist_ok=True, mode=0o700)
    os.chmod(directory / "tls", 0o700)
    creds = {name: {"user": name, "password": password()} for name in IDENTITIES}
    _write(directory / "credentials.json", (json.dumps(creds, indent=1) + "\n").encode())
    (directory / "only").mkdir(exist_ok=True, mode=0o700)
    for name, entry in creds.items():
        _write(directory / "only" / f"{name}.json", (json.dumps({name: entry}, indent=1) + "\n").encode())
    _write(directory / "usrpwd.txt", "".join(f"{c['user']}:{c['password']}\n" for c in creds.values()).encode())
    _write(directory / "radio.key", secrets.token_bytes(RADIO_KEY_BYTES))
    _tls(directory / "tls")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(formatter_class=HelpFormatter, prog="koi secrets", description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", metavar="DIR", help="the directory to write the secrets into (created, 0700)")
    ap.add_argument("--force", action="store_true", help="overwrite secrets already in DIR")
    return ap


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    d = Path(a.dir)
    try:
        make(d, a.force)
    except FileExistsError as exc:
        print(f"koi secrets: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"koi secrets: error: cannot write {d}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    print(f"wrote {d}: credentials.json, only/<identity>.json and usrpwd.txt ({len(IDENTITIES)} identities), radio.key, tls/ (CA and a "
          f"certificate per identity); files 0600")
    return 0


if __name__ == "__main__":
    sys.exit(main())
