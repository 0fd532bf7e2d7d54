"""`koi secrets`: the files, their modes, the passwords' strength, refusing to overwrite; identities."""

import base64
import json
import stat

import pytest

from koi.services.secrets.identities import IDENTITIES, IdentityError, load_identity
from koi.services.secrets.make import main, make


def test_secrets_hold_every_identity_with_strong_passwords_in_owner_only_files(tmp_path):
    d = tmp_path / "s"
    make(d)
    creds = json.loads((d / "credentials.json").read_text())
    assert set(creds) == set(IDENTITIES) == {"router", "tracker", "sim", "guidance", "policy", "radio", "record", "task",
                                              "trainer", "replay", "viewer"}
    pw = [c["password"] for c in creds.values()]
    assert all(c["user"] == name for name, c in creds.items()) and len(set(pw)) == len(pw)
    assert all(len(base64.urlsafe_b64decode(p + "=" * (-len(p) % 4))) >= 16 for p in pw)  # >= 128 bits, base64url
    lines = (d / "usrpwd.txt").read_text().splitlines()
    assert sorted(lines) == sorted(f"{c['user']}:{c['password']}" for c in creds.values())
    assert len((d / "radio.key").read_bytes()) == 32
    for name in IDENTITIES:
        assert json.loads((d / "only" / f"{name}.json").read_text()) == {name: creds[name]}
        assert (d / "tls" / f"{name}.pem").read_text().startswith("-----BEGIN CERTIFICATE-----")
    files = [p for p in d.rglob("*") if p.is_file()]
    assert files and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o700 for p in [d, d / "tls", d / "only"])


def test_the_certificates_chain_to_the_lab_ca_and_name_their_identity(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    make(tmp_path)
    ca = x509.load_pem_x509_certificate((tmp_path / "tls" / "ca.pem").read_bytes())
    for name in ("policy", "router"):
        cert = x509.load_pem_x509_certificate((tmp_path / "tls" / f"{name}.pem").read_bytes())
        ca.public_key().verify(cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm))
        assert cert.subject.rfc4514_string() == f"CN={name}"
    san = x509.load_pem_x509_certificate((tmp_path / "tls" / "router.pem").read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName).value
    assert "router" in san.get_values_for_type(x509.DNSName) and "localhost" in san.get_values_for_type(x509.DNSName)


def test_it_refuses_to_overwrite_without_force(tmp_path, capsys):
    assert main([str(tmp_path)]) == 0
    before = (tmp_path / "credentials.json").read_text()
    assert main([str(tmp_path)]) == 2
    assert "--force" in capsys.readouterr().err and (tmp_path / "credentials.json").read_text() == before
    assert main([str(tmp_path), "--force"]) == 0
    assert (tmp_path / "credentials.json").read_text() != before


def test_an_identity_is_read_from_the_secrets_directory_or_refused(tmp_path, monkeypatch):
    monkeypatch.delenv("KOI_SECRETS", raising=False)
    with pytest.raises(IdentityError, match="KOI_SECRETS"):
        load_identity("policy")
    make(tmp_path)
    monkeypatch.setenv("KOI_SECRETS", str(tmp_path))
    ident = load_identity("policy")
    assert ident.user == "policy" and ident.certificate == tmp_path / "tls" / "policy.pem"
    with pytest.raises(IdentityError, match="no such identity"):
        load_identity("mallory")
    # a container's file with its own entry only
    one = tmp_path / "one"
    one.mkdir()
    (one / "credentials.json").write_text((tmp_path / "only" / "sim.json").read_text())
    assert load_identity("sim", one).user == "sim"
    with pytest.raises(IdentityError, match="it holds: sim"):
        load_identity("policy", one)
