"""Scale-out security with zenoh's own mechanisms (issue 7; docs/operations.md): a test CA and
certificates (openssl), and the access-control block a router enforces for lvmd's roles.

Roles (a TOML file: `acquire = ["acq-1"]`, `fuse = ["fus-1"]`, `observe = ["viewer"]`, `sim = [...]`):
- everyone authenticated may subscribe to and query the site's keys, and hold liveliness;
- only `acquire` users may publish `obs`, `obsbatch`, `obsnode`, `status`, `alive`, and `diag/device/*`, and answer
  queries of `obs/*` (their recent observations) and `config`;
- only `fuse` users may publish `point`, `pointbatch`, `diag/fusion`, answer queries of `point/*` (the newest
  point per target) and `config`;
- `sim` users (simulators) may publish `truth`.
The ACL is default-deny: a message no rule allows is dropped by the router. Key expressions name
the `@v1` chunk literally (zenoh's `*` does not match a chunk that starts with `@`).
"""

from __future__ import annotations

import subprocess
import tomllib
from pathlib import Path

ROLES = ("acquire", "fuse", "observe", "sim")


def load_roles(path: str) -> dict[str, list[str]]:
    doc = tomllib.loads(Path(path).read_text())
    bad = [k for k in doc if k not in ROLES]
    if bad:
        raise ValueError(f"{path}: unknown role(s) {bad}; expected {ROLES}")
    for k, v in doc.items():
        if not isinstance(v, list) or not all(isinstance(u, str) and u for u in v):
            raise ValueError(f"{path}: {k} must be a list of user names")
    return {k: list(doc.get(k, [])) for k in ROLES}


def acl_config(roles: dict[str, list[str]], site: str = "*") -> dict:
    """Zenoh's `access_control` block for the roles (module docstring)."""
    base = f"lvm/@v1/{site}"
    everyone = sorted({u for users in roles.values() for u in users})

    def rule(rid, messages, keys, flows=("ingress",)):
        return {"id": rid, "permission": "allow", "flows": list(flows), "messages": messages, "key_exprs": keys}

    rules = [
        rule(
            "subscribe",
            ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
            [f"{base}/**"],
            ("ingress", "egress"),
        ),
        rule("deliver", ["put", "delete", "reply", "liveliness_token"], [f"{base}/**"], ("egress",)),
        rule(
            "acquire",
            ["put", "delete", "liveliness_token"],
            [
                f"{base}/{k}/**"
                for k in ("obs", "obsbatch", "obsnode", "obsjson", "status", "alive", "diag/device", "calib")
            ],
        ),
        # an acquisition node answers for its recent observations and the site config (late joiners)
        rule(
            "acquire-serve", ["declare_queryable", "reply"], [f"{base}/obs/**", f"{base}/obsbatch/**", f"{base}/config"]
        ),
        rule(
            "fuse",
            ["put", "delete", "declare_queryable", "reply"],
            [f"{base}/{k}/**" for k in ("point", "pointbatch", "calib")]
            + [f"{base}/diag/fusion", f"{base}/status/fusion", f"{base}/config"],
        ),
        rule("sim", ["put", "delete"], [f"{base}/truth/**", f"{base}/diag/sim"]),
    ]
    subjects, policies = [], []
    if everyone:
        subjects.append({"id": "authenticated", "usernames": everyone})
        policies.append({"rules": ["subscribe", "deliver"], "subjects": ["authenticated"]})
    for role, role_rules in (("acquire", ["acquire", "acquire-serve"]), ("fuse", ["fuse"]), ("sim", ["sim"])):
        if roles.get(role):
            subjects.append({"id": f"role-{role}", "usernames": roles[role]})
            policies.append({"rules": role_rules, "subjects": [f"role-{role}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def make_certs(
    out_dir: str, names: list[str], days: int = 365, extra_san: list[str] | None = None
) -> dict[str, dict[str, str]]:
    """A test CA (ca.pem, ca.key) and, per name, a key and a certificate signed by it with the name,
    `localhost` and 127.0.0.1 as subject alternative names. For tests and first setups: a site
    should use its own PKI."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    for san in extra_san or []:
        kind, _, value = san.partition(":")
        if kind not in ("DNS", "IP") or not value or any(c in value for c in ",\n"):
            raise ValueError(f"subject alternative name {san!r}: expected DNS:name or IP:address")
    for n in names:
        if not n or any(c in n for c in "/\\\n,=") or n.startswith("."):
            raise ValueError(f"certificate name {n!r}: expected a plain name such as router or acq-1")

    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True)

    ca_key, ca = out / "ca.key", out / "ca.pem"
    if not ca.exists():
        run(
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-keyout",
            str(ca_key),
            "-out",
            str(ca),
            "-days",
            str(days),
            "-subj",
            "/CN=lvmd test CA",
        )
        ca_key.chmod(0o600)
    made = {}
    for n in names:
        sans = ",".join([f"DNS:{n}", "DNS:localhost", "IP:127.0.0.1", *(extra_san or [])])
        key, csr, crt, ext = out / f"{n}.key", out / f"{n}.csr", out / f"{n}.pem", out / f"{n}.ext"
        ext.write_text(
            f"subjectAltName={sans}\n"
            "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\n"
            "extendedKeyUsage=serverAuth,clientAuth\n"
        )
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={n}")
        run(
            "x509",
            "-req",
            "-in",
            str(csr),
            "-CA",
            str(ca),
            "-CAkey",
            str(ca_key),
            "-CAcreateserial",
            "-out",
            str(crt),
            "-days",
            str(days),
            "-extfile",
            str(ext),
        )
        csr.unlink()
        ext.unlink()
        key.chmod(0o600)
        made[n] = {"certificate": str(crt), "private_key": str(key), "root_ca": str(ca)}
    return made
