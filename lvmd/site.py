"""The site file (DESIGN.md §7, TOML): sensors, devices, probes, zenoh, diagnostics.

`load_site` validates everything up front and raises `SiteError("<file>", "<key>", what)`, so a
daemon never starts half-configured. Nothing in a site file is executed.

Additive extension of the §7 contract (no version bump: every §7 file still loads unchanged):
`[[device]]` tables describe a physical device whose bytes feed several sensors (a Cricket listener
on the probe hears many ceiling beacons; each beacon is a sensor). A `[[sensor]]` with its own
`driver`/`transport` is still a device by itself. `[diagnostics]` holds α and the dof rule.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

from lvmd import tables
from lvmd.errors import SiteError
from lvmd.geometry import rotation
from lvmd.model import KIND_COMPONENTS

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MAX_SITE_BYTES = 4 * 1024 * 1024
ZENOH_MODES = ("peer", "client", "router")


@dataclass
class Sigma:
    """A-priori standard uncertainties: σ_d = d + d_rel·distance (m), σ_θ, σ_φ (rad)."""

    d: float = 0.0
    d_rel: float = 0.0
    theta: float = 0.0
    phi: float = 0.0

    def distance(self, dist: float | np.ndarray) -> float | np.ndarray:
        return self.d + self.d_rel * dist


@dataclass
class SensorConfig:
    id: str
    system: str
    kind: str
    position: np.ndarray
    rotation_angles: np.ndarray
    sigma: Sigma
    driver: str | None = None
    transport: str | None = None
    params: dict[str, dict[str, Any]] = field(default_factory=dict)
    #: the pose's covariance from a calibration (x, y, z, ω, φ, κ; 3×3 for a distance sensor), SI
    pose_cov: np.ndarray | None = None
    #: the calibration that gave the pose (its id), if any
    calibration: str | None = None

    @cached_property
    def R(self) -> np.ndarray:
        """R(ω, φ, κ), computed once (fusion asks for it for every observation)."""
        return rotation(*self.rotation_angles)

    @property
    def boresight(self) -> np.ndarray:
        """The local +z axis in the global frame: the direction the sensor faces."""
        return self.R[:, 2]


@dataclass
class DeviceConfig:
    id: str
    driver: str
    transport: str
    options: dict[str, Any] = field(default_factory=dict)
    where: str = ""  # its table in the site file, for errors: "device[2] (id='lt-1')"


@dataclass
class ProbeConfig:
    """A two-target probe with its tip on line AB (book §3.1.2, eq. 3.6)."""

    id: str
    targets: tuple[str, str]
    tip: str
    d_AB: float
    d_AV: float
    sigma_d_AB: float = 1e-5
    sigma_d_AV: float = 1e-5
    sigma_AB: float | None = None  # empirical σ̂_AB of book eq. 6.10; None: use propagated σ


@dataclass
class BodyConfig:
    """A rigid body with several targets (coordinates in the body frame, m), an optional tip and an
    optional inclinometer mounted on it: the fusion solves its 6-DoF pose per epoch (docs/fusion-modes.md)."""

    id: str
    targets: dict[str, np.ndarray]
    tip: str | None = None
    tip_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    tilt: str | None = None  # the inclinometer's sensor id (kind tilt)
    tilt_rotation: np.ndarray = field(default_factory=lambda: np.zeros(3))  # its frame in the body's (ω, φ, κ)


@dataclass
class ZenohSettings:
    mode: str = "peer"
    listen: list[str] = field(default_factory=lambda: [DEFAULT_ENDPOINT])
    connect: list[str] = field(default_factory=list)
    #: TLS (zenoh's own): {"root_ca": PEM, "certificate": PEM, "private_key": PEM, "mtls": bool}
    tls: dict[str, Any] = field(default_factory=dict)
    #: user/password authentication: this node's user and the file holding its password
    user: str | None = None
    password_file: str | None = None
    #: how an acquisition node publishes observations (lvmd.batching): "batch", "json" or "both"
    obs_wire: str = "auto"
    #: how a fusion node publishes points (lvmd.pointbatch): "json", "batch" or "both"
    point_wire: str = "json"


@dataclass
class DiagnosticsSettings:
    """`[diagnostics]`: the on-line checks of book ch. 6 (docs/diagnostics.md)."""

    alpha: float = 0.05
    dof_mode: str = "redundancy"  # "redundancy" (N − 3) or "book" (N − 1), book_ch6-8 E2
    per_link_alpha: str = "book"  # D2: "book" (α per link) or "sidak" (α for the epoch)
    exclude_and_resolve: bool = False  # drop the one suspect observation, re-solve: "degraded"
    domain: str = "warn"  # D1 outside the operating domain: "warn" or "reject"
    sigma_test: str = "warn"  # D5 a-priori vs a-posteriori σ: "warn" or "reject"


FUSION_MODES = ("epoch", "static", "dynamic")


@dataclass
class FusionSettings:
    """`[fusion]`: how each target is fused (DESIGN.md §11; docs/fusion-modes.md)."""

    mode: str = "epoch"  # every target: "epoch", "static" (averaged) or "dynamic" (tracked)
    targets: dict[str, str] = field(default_factory=dict)  # per-target mode
    static_period_s: float = 1.0  # averaging period (book: 1 s MScMS-II, 2 s iGPS)
    dynamic_accel: float = 1.0  # m/s²: σ of the white-noise acceleration of the tracked target
    dynamic_history_s: float = 0.5  # out-of-order observations accepted this far back
    dynamic_rate_hz: float = 0.0  # points published per target per second (0: one per update)
    dynamic_gate_alpha: float = 0.001  # innovation gate: false-rejection rate of a good observation

    def mode_of(self, target: str | None) -> str:
        return self.targets.get(target, self.mode) if target is not None else "epoch"


@dataclass
class Site:
    name: str
    epoch_window_s: float
    sensors: dict[str, SensorConfig]
    devices: dict[str, DeviceConfig]
    probes: dict[str, ProbeConfig]
    zenoh: ZenohSettings
    diagnostics: DiagnosticsSettings
    source: str = "<site>"
    fusion: FusionSettings = field(default_factory=FusionSettings)
    document: dict[str, Any] = field(default_factory=dict)
    bodies: dict[str, BodyConfig] = field(default_factory=dict)

    @cached_property
    def has_pose_cov(self) -> bool:
        """Whether any sensor has a calibrated pose covariance (the fusion then carries it)."""
        return any(s.pose_cov is not None for s in self.sensors.values())

    def body_of(self, target: str | None) -> BodyConfig | None:
        """The rigid body this target is on, if any."""
        for b in self.bodies.values():
            if target in b.targets:
                return b
        return None

    def body_of_tilt(self, sensor: str) -> BodyConfig | None:
        """The rigid body this inclinometer is mounted on, if any."""
        for b in self.bodies.values():
            if b.tilt == sensor:
                return b
        return None

    def probe_of(self, target: str) -> ProbeConfig | None:
        for p in self.probes.values():
            if target in p.targets:
                return p
        return None

    def to_json_dict(self) -> dict[str, Any]:
        """The site as served on the config queryable: the parsed TOML document, verbatim."""
        return self.document


#: `[zenoh] obs_wire`: lvm.obsbatch/1 batches and lvm.obs/1 copies while a subscriber matches
#: obs/<sensor> (auto, the default: lvmd.plainobs), batches alone, lvm.obs/1 JSON per observation,
#: both always, or a node's batches of one flush in one lvm.obsnode/1 sample (lvmd.batching, lvmd.obsnode).
OBS_WIRES = ("auto", "batch", "json", "both", "node")
#: `[zenoh] point_wire`: lvm.point/1 JSON per point, lvm.pointbatch/1 per target and step, or both.
POINT_WIRES = ("json", "batch", "both")


def parse_zenoh(z_t: dict[str, Any], source: str = "<site>") -> ZenohSettings:
    """The `[zenoh]` table of a site file (or of a node file given with --zenoh-config)."""
    mode = tables.get(z_t, "mode", "zenoh", source, (str,), "peer")
    if mode not in ZENOH_MODES:
        raise SiteError(source, "zenoh.mode", f"expected one of {ZENOH_MODES}, got {mode!r}")
    tls = tables.get(z_t, "tls", "zenoh", source, (dict,), {})
    for k in tls:
        if k not in ("root_ca", "certificate", "private_key", "mtls"):
            raise SiteError(source, f"zenoh.tls.{k}", "unknown key; expected root_ca, certificate, private_key, mtls")
    zen = ZenohSettings(
        mode=mode,
        listen=tables.str_list(z_t, "listen", "zenoh", source, [DEFAULT_ENDPOINT] if mode != "client" else []),
        connect=tables.str_list(z_t, "connect", "zenoh", source, []),
        tls=dict(tls),
        user=tables.get(z_t, "user", "zenoh", source, (str,), None),
        password_file=tables.get(z_t, "password_file", "zenoh", source, (str,), None),
        obs_wire=tables.get(z_t, "obs_wire", "zenoh", source, (str,), "auto"),
        point_wire=tables.get(z_t, "point_wire", "zenoh", source, (str,), "json"),
    )
    for name, value, allowed in (("obs_wire", zen.obs_wire, OBS_WIRES), ("point_wire", zen.point_wire, POINT_WIRES)):
        if value not in allowed:
            raise SiteError(source, f"zenoh.{name}", f"expected one of {allowed}, got {value!r}")
    if (zen.user is None) != (zen.password_file is None):
        raise SiteError(
            source, "zenoh.user", "give both user and password_file (the password is never in the site file)"
        )
    return zen


#: The top-level tables of a site file (DESIGN.md §7; `design` is what `lvmd design --site-out` says
#: of the layout, kept for the reader).
TOP_LEVEL = ("site", "zenoh", "diagnostics", "fusion", "sensor", "device", "probe", "body", "design")


def parse_site(doc: dict[str, Any], source: str = "<site>") -> Site:
    """Build a validated Site from a parsed TOML document (DESIGN.md §7); a SiteError names the
    file and key of the first problem. An unknown top-level key is one: a misspelt `[[sensors]]`
    would otherwise give a site without sensors."""
    unknown = sorted(set(doc) - set(TOP_LEVEL))
    if unknown:
        raise SiteError(source, unknown[0], f"unknown table or key; expected one of {', '.join(TOP_LEVEL)}")
    site_t = tables.get(doc, "site", "(root)", source, (dict,))
    name = tables.get(site_t, "name", "site", source, (str,))
    if not name or "/" in name or any(c in name for c in "*$?#@ "):
        raise SiteError(source, "site.name", f"must be one zenoh key chunk without */$?#@ or spaces: {name!r}")
    window = tables.number(site_t, "epoch_window_s", "site", source, 0.005, positive=True)

    zen = parse_zenoh(tables.get(doc, "zenoh", "(root)", source, (dict,), {}), source)

    diag = _diagnostics_settings(tables.get(doc, "diagnostics", "(root)", source, (dict,), {}), source)
    fusion = _fusion_settings(tables.get(doc, "fusion", "(root)", source, (dict,), {}), source)
    sensors, devices = _sensors(doc, source)
    devices = _devices(doc, source, devices)
    probes = _probes(doc, source)
    bodies = _bodies(doc, source, sensors, probes)
    return Site(
        name=name,
        epoch_window_s=window,
        sensors=sensors,
        devices=devices,
        probes=probes,
        zenoh=zen,
        diagnostics=diag,
        source=source,
        document=doc,
        fusion=fusion,
        bodies=bodies,
    )


def _bodies(
    doc: dict[str, Any], source: str, sensors: dict[str, SensorConfig], probes: dict[str, ProbeConfig]
) -> dict[str, BodyConfig]:
    """`[[body]]` tables: targets (label → body-frame coordinates), tip, tilt sensor."""
    bodies: dict[str, BodyConfig] = {}
    taken = {t for p in probes.values() for t in p.targets}
    for i, b in enumerate(tables.get(doc, "body", "(root)", source, (list,), [])):
        where = f"body[{i}]"
        if not isinstance(b, dict):
            raise SiteError(source, where, "expected a table")
        bid = tables.get(b, "id", where, source, (str,))
        where = f"body[{i}] (id={bid!r})"
        if bid in bodies or bid in probes:
            raise SiteError(source, f"{where}.id", "duplicate body or probe id")
        tt = tables.get(b, "targets", where, source, (dict,))
        if not tt:
            raise SiteError(source, f"{where}.targets", "a body needs targets")
        targets = {k: tables.vec3(tt, k, f"{where}.targets", source) for k in tt}
        clash = sorted(set(targets) & taken)
        if clash:
            raise SiteError(source, f"{where}.targets", f"{', '.join(clash)} already on another body or probe")
        taken |= set(targets)
        tilt = tables.get(b, "tilt", where, source, (str,), None)
        if tilt is not None and (tilt not in sensors or sensors[tilt].kind != "tilt"):
            raise SiteError(source, f"{where}.tilt", f"{tilt!r} is not a tilt sensor of the site")
        bodies[bid] = BodyConfig(
            id=bid,
            targets=targets,
            tip=tables.get(b, "tip", where, source, (str,), None),
            tip_offset=tables.vec3(b, "tip_offset", where, source, [0.0, 0.0, 0.0]),
            tilt=tilt,
            tilt_rotation=tables.vec3(b, "tilt_rotation", where, source, [0.0, 0.0, 0.0]),
        )
    return bodies


def _diagnostics_settings(d_t: dict, source: str) -> DiagnosticsSettings:
    alpha = tables.number(d_t, "alpha", "diagnostics", source, 0.05, positive=True)
    if not alpha < 1:
        raise SiteError(source, "diagnostics.alpha", f"must be in (0, 1), got {alpha}")
    dof_mode = tables.get(d_t, "dof_mode", "diagnostics", source, (str,), "redundancy")
    if dof_mode not in ("redundancy", "book"):
        raise SiteError(source, "diagnostics.dof_mode", f"expected 'redundancy' or 'book', got {dof_mode!r}")
    choices = {}
    for key, allowed in (
        ("per_link_alpha", ("book", "sidak")),
        ("domain", ("warn", "reject")),
        ("sigma_test", ("warn", "reject")),
    ):
        choices[key] = tables.get(d_t, key, "diagnostics", source, (str,), allowed[0])
        if choices[key] not in allowed:
            raise SiteError(source, f"diagnostics.{key}", f"expected one of {allowed}, got {choices[key]!r}")
    diag = DiagnosticsSettings(
        alpha=alpha,
        dof_mode=dof_mode,
        exclude_and_resolve=tables.get(d_t, "exclude_and_resolve", "diagnostics", source, (bool,), False),
        **choices,
    )
    if diag.exclude_and_resolve and diag.dof_mode == "book":
        raise SiteError(
            source,
            "diagnostics.exclude_and_resolve",
            "exclude-and-resolve is an extension of the book: it cannot be combined with dof_mode = 'book'",
        )
    return diag


def _sensors(doc: dict[str, Any], source: str) -> tuple[dict[str, SensorConfig], dict[str, DeviceConfig]]:
    """`[[sensor]]` tables; a sensor with its own driver and transport is also a device."""
    sensors: dict[str, SensorConfig] = {}
    devices: dict[str, DeviceConfig] = {}
    for i, s in enumerate(tables.get(doc, "sensor", "(root)", source, (list,), [])):
        where = f"sensor[{i}]"
        if not isinstance(s, dict):
            raise SiteError(source, where, "expected a table")
        sid = tables.get(s, "id", where, source, (str,))
        where = f"sensor[{i}] (id={sid!r})"
        if sid in sensors:
            raise SiteError(source, f"{where}.id", "duplicate sensor id")
        kind = tables.get(s, "kind", where, source, (str,))
        if kind not in KIND_COMPONENTS:
            raise SiteError(source, f"{where}.kind", f"expected one of {sorted(KIND_COMPONENTS)}, got {kind!r}")
        sig_t = tables.get(s, "sigma", where, source, (dict,), {})
        sigma = Sigma(
            d=tables.number(sig_t, "d", f"{where}.sigma", source, 0.0, nonneg=True),
            d_rel=tables.number(sig_t, "d_rel", f"{where}.sigma", source, 0.0, nonneg=True),
            theta=tables.number(sig_t, "theta", f"{where}.sigma", source, 0.0, nonneg=True),
            phi=tables.number(sig_t, "phi", f"{where}.sigma", source, 0.0, nonneg=True),
        )
        if kind in ("distance", "hybrid") and sigma.d <= 0 and sigma.d_rel <= 0:
            raise SiteError(source, f"{where}.sigma.d", "a distance sensor needs sigma.d or sigma.d_rel > 0")
        params = {k: v for k, v in s.items() if isinstance(v, dict) and k != "sigma"}
        sensor = SensorConfig(
            id=sid,
            system=tables.get(s, "system", where, source, (str,), sid),
            kind=kind,
            position=tables.vec3(s, "position", where, source),
            rotation_angles=tables.vec3(s, "rotation", where, source, [0.0, 0.0, 0.0]),
            sigma=sigma,
            driver=tables.get(s, "driver", where, source, (str,), None),
            transport=tables.get(s, "transport", where, source, (str,), None),
            params=params,
            pose_cov=tables.pose_cov(s, kind, where, source),
            calibration=tables.get(s, "calibration", where, source, (str,), None),
        )
        sensors[sid] = sensor
        if sensor.driver and sensor.transport:
            devices[sid] = DeviceConfig(sid, sensor.driver, sensor.transport, {"sensor": sid}, where)

    return sensors, devices


def _devices(doc: dict[str, Any], source: str, devices: dict[str, DeviceConfig]) -> dict[str, DeviceConfig]:
    """`[[device]]` tables, after the sensors that are devices themselves."""
    for i, dv in enumerate(tables.get(doc, "device", "(root)", source, (list,), [])):
        where = f"device[{i}]"
        if not isinstance(dv, dict):
            raise SiteError(source, where, "expected a table")
        did = tables.get(dv, "id", where, source, (str,))
        where = f"device[{i}] (id={did!r})"
        if did in devices:
            raise SiteError(source, f"{where}.id", "duplicate device id")
        opts = {k: v for k, v in dv.items() if k not in ("id", "driver", "transport")}
        devices[did] = DeviceConfig(
            id=did,
            driver=tables.get(dv, "driver", where, source, (str,)),
            transport=tables.get(dv, "transport", where, source, (str,)),
            options=opts,
            where=where,
        )

    return devices


def _probes(doc: dict[str, Any], source: str) -> dict[str, ProbeConfig]:
    """`[[probe]]` tables: two targets, a tip, their distances (book eq. 3.6)."""
    probes: dict[str, ProbeConfig] = {}
    for i, p in enumerate(tables.get(doc, "probe", "(root)", source, (list,), [])):
        where = f"probe[{i}]"
        if not isinstance(p, dict):
            raise SiteError(source, where, "expected a table")
        pid = tables.get(p, "id", where, source, (str,))
        where = f"probe[{i}] (id={pid!r})"
        targets = tables.str_list(p, "targets", where, source)
        if len(targets) != 2 or targets[0] == targets[1]:
            raise SiteError(source, f"{where}.targets", f"expected two distinct target ids, got {targets!r}")
        d_AB = tables.number(p, "d_AB", where, source, positive=True)
        d_AV = tables.number(p, "d_AV", where, source, positive=True)
        sigma_AB = tables.number(p, "sigma_AB", where, source, positive=True) if "sigma_AB" in p else None
        probes[pid] = ProbeConfig(
            id=pid,
            targets=(targets[0], targets[1]),
            tip=tables.get(p, "tip", where, source, (str,)),
            d_AB=d_AB,
            d_AV=d_AV,
            sigma_d_AB=tables.number(p, "sigma_d_AB", where, source, 1e-5, nonneg=True),
            sigma_d_AV=tables.number(p, "sigma_d_AV", where, source, 1e-5, nonneg=True),
            sigma_AB=sigma_AB,
        )
    return probes


def _fusion_settings(f_t: dict, source: str) -> FusionSettings:
    mode = tables.get(f_t, "mode", "fusion", source, (str,), "epoch")
    if mode not in FUSION_MODES:
        raise SiteError(source, "fusion.mode", f"expected one of {FUSION_MODES}, got {mode!r}")
    targets = tables.get(f_t, "targets", "fusion", source, (dict,), {})
    for t, m in targets.items():
        if m not in FUSION_MODES:
            raise SiteError(source, f"fusion.targets.{t}", f"expected one of {FUSION_MODES}, got {m!r}")
    return FusionSettings(
        mode=mode,
        targets=dict(targets),
        static_period_s=tables.number(f_t, "static_period_s", "fusion", source, 1.0, positive=True),
        dynamic_accel=tables.number(f_t, "dynamic_accel", "fusion", source, 1.0, positive=True),
        dynamic_history_s=tables.number(f_t, "dynamic_history_s", "fusion", source, 0.5, positive=True),
        dynamic_rate_hz=tables.number(f_t, "dynamic_rate_hz", "fusion", source, 0.0, nonneg=True),
        dynamic_gate_alpha=tables.number(f_t, "dynamic_gate_alpha", "fusion", source, 0.001, positive=True),
    )


def _read_toml(path: str | Path) -> tuple[dict[str, Any], str]:
    p = Path(path)
    source = str(p)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise SiteError(source, "(file)", f"cannot read: {e.strerror}") from None
    if len(data) > MAX_SITE_BYTES:
        raise SiteError(source, "(file)", f"larger than {MAX_SITE_BYTES} bytes")
    try:
        doc = tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise SiteError(source, "(file)", "not UTF-8 text") from None
    except tomllib.TOMLDecodeError as e:
        raise SiteError(source, "(toml)", str(e)) from None
    return doc, source


def load_site(path: str | Path) -> Site:
    """Read and validate a site file; every problem is a SiteError naming the file and key."""
    doc, source = _read_toml(path)
    return parse_site(doc, source)


def load_zenoh_file(path: str | Path) -> ZenohSettings:
    """The `[zenoh]` table of a TOML file (a node file, or any site file): how this node joins the
    bus when its site comes from the config queryable (`lvmd run --site-from-bus`)."""
    doc, source = _read_toml(path)
    return parse_zenoh(tables.get(doc, "zenoh", "(root)", source, (dict,)), source)


def site_from_document(doc: Any, source: str) -> Site:
    """A site from the config queryable's JSON (the site file's TOML document), size-checked."""
    if not isinstance(doc, dict):
        raise SiteError(source, "(document)", f"expected a JSON object, got {type(doc).__name__}")
    return parse_site(doc, source)
