"""TLS material for the simulated Spot: a fresh CA and a server certificate for ``*.spot.robot``.

The bosdyn client connects to the robot's address but checks the certificate against a service authority such
as ``auth.spot.robot`` (``grpc.ssl_target_name_override``), so the server certificate names the wildcard.
The client trusts the CA through the SDK's certificate loading (``SpotConfig.ca_cert``).
"""

from __future__ import annotations

import datetime
import tempfile
from dataclasses import dataclass
from pathlib import Path

from camteleop.errors import CamTeleopError

#: Names the server certificate covers: every service authority the client uses.
SERVER_NAMES = ("*.spot.robot", "spot.robot")


@dataclass(frozen=True)
class TlsFiles:
    """PEM files written by :func:`make_tls_files`.

    Attributes:
        ca_cert: The CA certificate (give it to the client).
        server_cert: The server certificate, signed by the CA.
        server_key: The server's private key.
    """

    ca_cert: Path
    server_cert: Path
    server_key: Path


def make_tls_files(directory: str | Path | None = None, *, days: int = 7) -> TlsFiles:
    """Generate a CA and a ``*.spot.robot`` server certificate (ECDSA P-256) and write them as PEM files.

    Args:
        directory: Folder to write into (made if missing); None: a new temporary folder.
        days: Validity of both certificates.

    Raises:
        CamTeleopError: The folder cannot be written.
    """
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    folder = Path(tempfile.mkdtemp(prefix="camteleop-sim-spot-")) if directory is None else Path(directory)
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)

    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "camteleop simulated Spot CA")])
    ca_cert = (x509.CertificateBuilder().subject_name(ca_name).issuer_name(ca_name)
               .public_key(ca_key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(start).not_valid_after(end)
               .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
               .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                            content_commitment=False, key_encipherment=False,
                                            data_encipherment=False, key_agreement=False, encipher_only=False,
                                            decipher_only=False), critical=True)
               .sign(ca_key, hashes.SHA256()))

    key = ec.generate_private_key(ec.SECP256R1())
    cert = (x509.CertificateBuilder()
            .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, SERVER_NAMES[0])]))
            .issuer_name(ca_name).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(start).not_valid_after(end)
            .add_extension(x509.SubjectAlternativeName([x509.DNSName(n) for n in SERVER_NAMES]), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(ca_key, hashes.SHA256()))

    files = TlsFiles(folder / "ca.pem", folder / "server.pem", folder / "server.key")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        files.ca_cert.write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
        files.server_cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
        files.server_key.write_bytes(key.private_bytes(serialization.Encoding.PEM,
                                                       serialization.PrivateFormat.PKCS8,
                                                       serialization.NoEncryption()))
        files.server_key.chmod(0o600)
    except OSError as exc:
        raise CamTeleopError(f"cannot write the simulated Spot's TLS files to {folder}: {exc}") from exc
    return files


__all__ = ["SERVER_NAMES", "TlsFiles", "make_tls_files"]
