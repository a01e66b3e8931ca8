"""The zenoh bus: the only door between acquisition and fusion (DESIGN.md §3, §8).

Key space (contract, DESIGN.md §8), `<site>` being one chunk:
    lvm/@v1/<site>/obs/<sensor>      lvm.obs/1 JSON, one sample per observation (by default while a
                                     subscriber matches: lvmd.plainobs)
    lvm/@v1/<site>/obsjson/<name>    liveliness token of a publisher whose observations are lvm.obs/1 only
    lvm/@v1/<site>/obsbatch/<device> lvm.obsbatch/1, the observations of one device read (lvmd.obsbatch)
    lvm/@v1/<site>/obsnode/<node>    lvm.obsnode/1, a node's lvm.obsbatch/1 batches of one flush (lvmd.obsnode)
    lvm/@v1/<site>/point/<target>    lvm.point/1 JSON, one sample per fused epoch
    lvm/@v1/<site>/pointbatch/<target> lvm.pointbatch/1, a target's points of one fusion step
    lvm/@v1/<site>/diag/<scope>      JSON events: errors, rejected input, device events
    lvm/@v1/<site>/status/<device>   JSON device status, every second and on change
    lvm/@v1/<site>/alive/<device>    liveliness token while the device is up
    lvm/@v1/<site>/truth/<target>    simulators only: ground truth as lvm.point/1
    lvm/@v1/<site>/config            queryable: the site file as JSON
Sessions are peers on explicit endpoints with multicast scouting off unless a site says otherwise.
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from lvmd.errors import BusError, WireError
from lvmd.model import MAX_SAMPLE_BYTES, dumps, parse_json
from lvmd.plainobs import Matching
from lvmd.site import DEFAULT_ENDPOINT, ZenohSettings

log = logging.getLogger("lvmd.bus")

PREFIX = "lvm/@v1"
JSON = zenoh.Encoding.APPLICATION_JSON
#: lvm.obsbatch/1 samples (lvmd.obsbatch): binary, named by its schema
OBSBATCH = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("lvm.obsbatch/1")
#: lvm.obsnode/1 samples (lvmd.obsnode): lvm.obsbatch/1 batches of one acquisition node's flush
OBSNODE = zenoh.Encoding.APPLICATION_OCTET_STREAM.with_schema("lvm.obsnode/1")
MAX_PASSWORD_BYTES = 1024


#: The zenoh attachment of an lvm.obs/1 sample that copies an observation also published in an
#: lvm.obsbatch/1 batch (`obs_wire = "both"`): fusion nodes and lvmd.obsfeed skip it, other
#: subscribers see an ordinary lvm.obs/1 sample.
COPY = b"lvm.obsbatch/1 copy"


def encoding_of(key: str) -> zenoh.Encoding:
    """The zenoh encoding of a sample on `key`: lvm.obsbatch/1 and lvm.obsnode/1 are binary."""
    if "/obsbatch/" in key:
        return OBSBATCH
    return OBSNODE if "/obsnode/" in key else JSON


class Subscription:
    """A zenoh subscriber and how many copies it skipped."""

    def __init__(self, sub: Any, skipped: list[int]) -> None:
        self._sub = sub
        self._skipped = skipped

    @property
    def copies_skipped(self) -> int:
        return self._skipped[0]

    def undeclare(self) -> None:
        self._sub.undeclare()


class Keys:
    """Key expressions of one site."""

    def __init__(self, site: str) -> None:
        self.site = site
        self.base = f"{PREFIX}/{site}"

    def obs(self, sensor: str = "*") -> str:
        return f"{self.base}/obs/{sensor}"

    def obsjson(self, name: str = "*") -> str:
        """Liveliness tokens of the publishers whose observations travel as lvm.obs/1 only (lvmd.plainobs)."""
        return f"{self.base}/obsjson/{name}"

    def obsbatch(self, device: str = "*") -> str:
        return f"{self.base}/obsbatch/{device}"

    def obsnode(self, node: str = "*") -> str:
        return f"{self.base}/obsnode/{node}"

    def point(self, target: str = "*") -> str:
        return f"{self.base}/point/{target}"

    def pointbatch(self, target: str = "*") -> str:
        return f"{self.base}/pointbatch/{target}"

    def pose(self, body: str = "*") -> str:
        return f"{self.base}/pose/{body}"

    def diag(self, scope: str = "**") -> str:
        return f"{self.base}/diag/{scope}"

    def status(self, device: str = "*") -> str:
        return f"{self.base}/status/{device}"

    def alive(self, device: str = "*") -> str:
        return f"{self.base}/alive/{device}"

    def truth(self, target: str = "*") -> str:
        return f"{self.base}/truth/{target}"

    @property
    def config(self) -> str:
        return f"{self.base}/config"

    @property
    def calibration(self) -> str:
        """`lvmd calibrate --live`'s progress (lvm.calibprogress/1, docs/wire-format.md)."""
        return f"{self.base}/calib/progress"


class ConfigDocument:
    """A zenoh configuration built key by key (the `insert_json5` of zenoh.Config), kept as a plain
    document: the same text configures a zenoh session here and zenoh's own `zenohd -c FILE`."""

    def __init__(self) -> None:
        self.doc: dict[str, Any] = {}

    def insert_json5(self, path: str, value: str) -> None:
        node = self.doc
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = json.loads(value)

    def text(self) -> str:
        return json.dumps(self.doc, indent=2)

    def zenoh(self) -> zenoh.Config:
        return zenoh.Config.from_json5(self.text())


def config_document(
    settings: ZenohSettings | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    mode: str | None = None,
    users_file: str | None = None,
    acl: dict | None = None,
) -> ConfigDocument:
    """The zenoh configuration of a session from site settings; explicit arguments override them.
    Multicast scouting is always off: explicit endpoints are what works in CI, containers and
    across subnets."""
    s = settings or ZenohSettings()
    cfg = ConfigDocument()
    cfg.insert_json5("mode", json.dumps(mode or s.mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    lst = s.listen if listen is None else listen
    con = s.connect if connect is None else connect
    if lst:
        cfg.insert_json5("listen/endpoints", json.dumps(lst))
    if con:
        cfg.insert_json5("connect/endpoints", json.dumps(con))
    apply_security(cfg, s, users_file, acl)
    return cfg


def make_config(*args: Any, **kwargs: Any) -> zenoh.Config:
    """`config_document(...)` as a zenoh.Config."""
    return config_document(*args, **kwargs).zenoh()


def apply_security(
    cfg: ConfigDocument, s: ZenohSettings, users_file: str | None = None, acl: dict | None = None
) -> None:
    """Zenoh's own TLS, user/password authentication and access control (docs/operations.md).
    The password is read from `password_file` (never kept in a site file)."""
    t = s.tls
    if t.get("root_ca"):
        cfg.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(t["root_ca"]))
    if t.get("certificate") and t.get("private_key"):
        for side in ("listen", "connect"):
            cfg.insert_json5(f"transport/link/tls/{side}_certificate", json.dumps(t["certificate"]))
            cfg.insert_json5(f"transport/link/tls/{side}_private_key", json.dumps(t["private_key"]))
    if t.get("mtls"):
        cfg.insert_json5("transport/link/tls/enable_mtls", "true")
    if s.user is not None:
        if s.password_file is None:
            raise ValueError(f"zenoh user {s.user!r} needs a password_file")
        with open(s.password_file, encoding="utf-8") as f:
            password = f.read(MAX_PASSWORD_BYTES + 1).strip()
        if not password or len(password) > MAX_PASSWORD_BYTES:
            raise ValueError(f"{s.password_file}: expected one password of 1..{MAX_PASSWORD_BYTES} bytes")
        cfg.insert_json5("transport/auth/usrpwd/user", json.dumps(s.user))
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    if users_file:
        cfg.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(users_file))
    if acl:
        cfg.insert_json5("access_control", json.dumps(acl))


def access_control_from_json5(text: str, where: str) -> dict:
    """Zenoh's own `access_control` block (JSON5), read by zenoh's parser: a ValueError names `where`."""
    try:
        cfg = zenoh.Config.from_json5('{"access_control": ' + text + "}")
    except Exception as e:  # zenoh's parser error is the message
        raise ValueError(f"{where}: not a zenoh access_control block: {e}") from None
    return json.loads(cfg.get_json("access_control"))


def open_router(doc: ConfigDocument, listen: list[str]) -> zenoh.Session:
    """A zenoh session in router mode from `doc`; a port, endpoint or TLS file zenoh refuses is a BusError."""
    try:
        return zenoh.open(doc.zenoh())
    except Exception as e:  # zenoh raises ZError for endpoints, ports, TLS files
        raise BusError(f"cannot start the router on {', '.join(listen)}: {str(e).split(' at /')[0]}") from None


def client_settings(connect: str | None) -> ZenohSettings:
    """Settings for a tool that only joins an existing bus (watch, devices, a simulator)."""
    return ZenohSettings(mode="peer", listen=[], connect=[connect or DEFAULT_ENDPOINT])


class Bus:
    """A zenoh session with lvm's key space, JSON payloads and cached publishers."""

    def __init__(self, site: str, settings: ZenohSettings | None = None, **overrides: Any) -> None:
        self.keys = Keys(site)
        s = settings or ZenohSettings()
        try:
            self.session = zenoh.open(make_config(settings, **overrides))
        except zenoh.ZError as e:
            where = overrides.get("connect") or s.connect or overrides.get("listen") or s.listen
            raise BusError(f"cannot open the zenoh session ({s.mode}, {where}): {str(e).split(' at ')[0]}") from None
        self._pubs: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._closed = False

    def _publisher(self, key: str):
        with self._lock:
            pub = self._pubs.get(key)
            if pub is None:
                # BLOCK, not zenoh's default DROP for puts: a congested link must slow the
                # publisher (where the loss, if any, is counted) rather than lose samples unseen
                pub = self.session.declare_publisher(
                    key,
                    encoding=encoding_of(key),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
                self._pubs[key] = pub
            return pub

    def put(self, key: str, payload: str | bytes, attachment: bytes | None = None) -> None:
        if self._closed:
            return
        if attachment is None:
            self._publisher(key).put(payload)
        else:
            self._publisher(key).put(payload, attachment=attachment)

    def matching(self, key: str) -> Matching:
        """Whether a subscriber matches `key` now and from now on (zenoh's matching status of its
        publisher): `.on`, updated by zenoh's thread."""
        return Matching(self._publisher(key))

    def announce_plain(self, name: str):
        """A liveliness token on obsjson/<name>: this publisher's observations are lvm.obs/1 only, so
        lvmd's readers subscribe to obs/* while it lives (lvmd.plainobs)."""
        return self.session.liveliness().declare_token(self.keys.obsjson(name))

    def put_json(self, key: str, obj: Any) -> None:
        self.put(key, dumps(obj))

    def diag(self, scope: str, event: str, **fields: Any) -> None:
        self.put_json(self.keys.diag(scope), {"event": event, "site": self.keys.site, **fields})

    def subscribe(self, key: str, callback: Callable[[str, bytes], None], skip_copies: bool = False):
        """Callback gets (key, payload bytes); exceptions in it are logged, never propagated.
        `skip_copies`: samples marked COPY (the lvm.obs/1 copies of batched observations, lvmd.batching)
        are not passed on; `copies_skipped` of the returned handle counts them."""
        skipped = [0]

        def handler(sample: zenoh.Sample) -> None:
            try:
                if skip_copies and sample.attachment is not None and sample.attachment.to_bytes() == COPY:
                    skipped[0] += 1
                    return
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # a subscriber callback must never kill zenoh's thread
                log.exception("subscriber callback for %s failed", key)

        return Subscription(self.session.declare_subscriber(key, handler), skipped)

    def alive_token(self, device: str):
        return self.session.liveliness().declare_token(self.keys.alive(device))

    def live_devices(self, timeout_s: float = 1.0) -> list[str]:
        out = []
        for reply in self.session.liveliness().get(self.keys.alive("*"), timeout=timeout_s):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr).rsplit("/", 1)[-1])
        return sorted(out)

    def watch_liveliness(self, callback: Callable[[str, bool], None], keys: Keys | None = None, key: str | None = None):
        """callback(device, alive) for each liveliness token of the site (`keys`: another site's, on
        this session; `key`: tokens other than alive/*), those already held first; exceptions in it
        are logged, never propagated."""

        def handler(sample: zenoh.Sample) -> None:
            try:
                callback(str(sample.key_expr).rsplit("/", 1)[-1], sample.kind == zenoh.SampleKind.PUT)
            except Exception:  # a callback must never kill zenoh's thread
                log.exception("liveliness callback failed")

        alive = key or (keys or self.keys).alive("*")
        return self.session.liveliness().declare_subscriber(alive, handler, history=True)

    def serve_config(self, document: dict) -> Any:
        payload = json.dumps(document, default=str)

        def handler(query: zenoh.Query) -> None:
            query.reply(self.keys.config, payload, encoding=JSON)

        return self.session.declare_queryable(self.keys.config, handler)

    def serve(self, key: str, replies: Callable[[], Sequence[tuple[str, str | bytes]]]) -> Any:
        """A queryable on `key` answering with `replies()` ((key, payload) pairs, each a reply);
        an exception in it is logged and the query gets no reply."""

        def handler(query: zenoh.Query) -> None:
            try:
                for k, payload in replies():
                    query.reply(k, payload, encoding=encoding_of(k))
            except Exception:  # a failing reply must never kill zenoh's thread
                log.exception("answering a query on %s failed", key)

        return self.session.declare_queryable(key, handler)

    def get(
        self, key: str, timeout_s: float = 2.0, max_bytes: int = MAX_SAMPLE_BYTES, every_reply: bool = False
    ) -> list[tuple[str, bytes]]:
        """(key, payload) of the replies to a query; replies over `max_bytes` are dropped and logged.
        `every_reply`: keep all replies (zenoh's default consolidation keeps the latest per key)."""
        out = []
        consolidation = zenoh.ConsolidationMode.NONE if every_reply else None
        for reply in self.session.get(key, timeout=timeout_s, consolidation=consolidation):
            if reply.ok is None:
                continue
            payload = reply.ok.payload.to_bytes()
            if len(payload) > max_bytes:
                log.warning(
                    "a reply on %s of %d bytes is over the %d-byte limit: ignored",
                    reply.ok.key_expr,
                    len(payload),
                    max_bytes,
                )
                continue
            out.append((str(reply.ok.key_expr), payload))
        return out

    def get_json(self, key: str, timeout_s: float = 2.0, max_bytes: int = MAX_SAMPLE_BYTES) -> list[Any]:
        """The JSON replies to a query (size-checked; unreadable replies are logged and skipped)."""
        out = []
        for k, payload in self.get(key, timeout_s, max_bytes):
            try:
                out.append(parse_json(payload, max_bytes))
            except WireError as e:
                log.warning("a reply on %s is not usable: %s", k, e)
        return out

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self.session.close()
        except Exception:
            log.debug("zenoh close failed", exc_info=True)
