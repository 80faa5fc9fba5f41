"""The plant parameter set: loaded once from TOML, validated, resolved to the paper's symbols.

The file (config/plant.toml, config/plant-ngt.toml) holds the primary values, each
with its source. :func:`load_plant_params` validates them (unknown, missing and
non-physical keys are refused, naming the key and the file) and derives the rest:
the shear modulus G, the normal force per wheel F_N, the contact ellipse a, b (Hertz),
the Kalker coefficients C11, C22, C23 (Kalker's table), the extended coefficients
c11, c22, c23 of eq. (13) of Schwarz, Heckmann, Keck, Modelica Conference 2015, and the
geometric constants Gamma, zeta, eta, r_bar.

Accepted ranges (the fields' bounds, refused on load with the key and the file named):
f <= 2 m, r0 <= 1 m, e <= 30 m, d <= 0.2 rad, E 1e9..1e12 Pa, nu 0..0.5, mu <= 1,
g <= 20 m/s^2, k >= 0, every other primary value > 0; track "roller" (finite rR) or
"rail" (rR infinite).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from roller_rig.plant.hertz import hertz_ellipse
from roller_rig.plant.kalker import kalker_coefficients
from roller_rig.rig.config import CONFIG_DIR, bounded, from_table, load_toml
from roller_rig.rig.errors import ConfigError

DEFAULT_PLANT_CONFIG = CONFIG_DIR / "plant.toml"


@dataclass(frozen=True)
class Geometry:
    """Running-gear and contact geometry [m, rad]."""

    track: str = bounded(choices=("roller", "rail"))
    f: float = bounded(gt=0.0, le=2.0, unit="m")
    r0: float = bounded(gt=0.0, le=1.0, unit="m")
    e: float = bounded(gt=0.0, le=30.0, unit="m")
    d: float = bounded(gt=0.0, le=0.2, unit="rad")
    crown_radius: float = bounded(gt=0.0, unit="m")
    rR: float = bounded(gt=0.0, unit="m", default=math.inf)


@dataclass(frozen=True)
class Material:
    """Elastic constants of wheel and roller/rail steel."""

    E: float = bounded(gt=1e9, le=1e12, unit="Pa")
    nu: float = bounded(ge=0.0, le=0.5)


@dataclass(frozen=True)
class Inertia:
    """Masses and inertias, yaw stiffness."""

    M: float = bounded(gt=0.0, unit="kg")
    m: float = bounded(gt=0.0, unit="kg")
    B: float = bounded(gt=0.0, unit="kg m^2")
    C: float = bounded(gt=0.0, unit="kg m^2")
    k: float = bounded(ge=0.0, unit="N m/rad")


@dataclass(frozen=True)
class Contact:
    """Friction and gravity."""

    mu: float = bounded(gt=0.0, le=1.0)
    g: float = bounded(gt=0.0, le=20.0, unit="m/s^2")


@dataclass(frozen=True)
class PlantFile:
    """The layout of a plant TOML file."""

    name: str
    geometry: Geometry
    material: Material
    inertia: Inertia
    contact: Contact


@dataclass(frozen=True)
class PlantParams:
    """Resolved plant parameters in SI units, named by the paper's symbols.

    Primary: M, m [kg] (frame; one axle bridge with its two wheels), B [kg m^2] (bridge
    yaw and roll inertia), C [kg m^2] (wheel rolling inertia), k [N m/rad] (yaw
    stiffness bridge-frame), d [rad] (cone angle), f [m] (gauge), r0 [m] (nominal
    rolling radius), rR [m] (roller radius, inf on a real track), e [m] (wheel base),
    g [m/s^2], mu [-], E [Pa], nu [-], crown_radius [m] (transverse radius of the
    roller/rail running surface).
    Derived: G [Pa], F_N [N] (static normal force per wheel, (2m+M) g / 4), a, b [m]
    (contact semi-axes, x and y), C11, C22, C23 [-] (Kalker), c11, c22 [N], c23 [N m]
    (eq. 13), Gamma [1/m] (eq. 5), r_bar [m] (eq. 9), zeta = 1 + Gamma r0, eta =
    1 + Gamma r_bar, inv_r0_rR [1/m] = 1/(r0 + rR) (0 on a real track).
    """

    name: str
    track: str
    M: float
    m: float
    B: float
    C: float
    k: float
    d: float
    f: float
    r0: float
    rR: float
    e: float
    g: float
    mu: float
    E: float
    nu: float
    crown_radius: float
    G: float
    F_N: float
    a: float
    b: float
    C11: float
    C22: float
    C23: float
    c11: float
    c22: float
    c23: float
    Gamma: float
    r_bar: float
    zeta: float
    eta: float
    inv_r0_rR: float

    def replace(self, **changes: Any) -> PlantParams:
        """A copy with primary values changed and every derived value recomputed."""
        primary = {k: getattr(self, k) for k in _PRIMARY}
        unknown = set(changes) - set(_PRIMARY)
        if unknown:
            raise ValueError(f"not primary parameters: {sorted(unknown)}")
        primary.update(changes)
        return resolve(**primary)

    def as_json(self) -> dict[str, Any]:
        """All parameters keyed by symbol; inf becomes the string "inf" (JSON has no inf)."""
        out: dict[str, Any] = {}
        for k, v in dataclasses.asdict(self).items():
            out[k] = "inf" if isinstance(v, float) and math.isinf(v) else v
        return out


_PRIMARY = (
    "name", "track", "M", "m", "B", "C", "k", "d", "f", "r0", "rR", "e", "g", "mu",
    "E", "nu", "crown_radius",
)


def resolve(
    *,
    name: str,
    track: str,
    M: float,
    m: float,
    B: float,
    C: float,
    k: float,
    d: float,
    f: float,
    r0: float,
    rR: float,
    e: float,
    g: float,
    mu: float,
    E: float,
    nu: float,
    crown_radius: float,
) -> PlantParams:
    """Derive G, F_N, a, b, Kalker and the geometric constants from primary values."""
    if track == "rail":
        rR = math.inf
    elif not math.isfinite(rR):
        raise ValueError("track = 'roller' needs a finite roller radius rR")
    if f / 2.0 - r0 * d <= 0.0:
        raise ValueError(f"cone angle d = {d} too large for f = {f}, r0 = {r0} (f/2 <= r0 d)")
    G = E / (2.0 * (1.0 + nu))
    F_N = (2.0 * m + M) * g / 4.0
    # Relative curvatures (Hertz): rolling direction: wheel 1/r0 + roller 1/rR;
    # lateral: the conical wheel is straight (0), the roller/rail crowned (1/crown_radius).
    A_x = 0.5 * (1.0 / r0 + (0.0 if math.isinf(rR) else 1.0 / rR))
    B_y = 0.5 * (1.0 / crown_radius)
    ell = hertz_ellipse(F_N, A_x, B_y, E, nu)
    kc = kalker_coefficients(ell.a_over_b, nu)
    ab = ell.a * ell.b
    Gamma = d / (f / 2.0 - r0 * d)
    r_bar = r0 + d * f / 2.0
    return PlantParams(
        name=name, track=track, M=M, m=m, B=B, C=C, k=k, d=d, f=f, r0=r0, rR=rR, e=e, g=g,
        mu=mu, E=E, nu=nu, crown_radius=crown_radius, G=G, F_N=F_N, a=ell.a, b=ell.b,
        C11=kc.C11, C22=kc.C22, C23=kc.C23,
        c11=ab * G * kc.C11, c22=ab * G * kc.C22, c23=ab**1.5 * G * kc.C23,
        Gamma=Gamma, r_bar=r_bar, zeta=1.0 + Gamma * r0, eta=1.0 + Gamma * r_bar,
        inv_r0_rR=0.0 if math.isinf(rR) else 1.0 / (r0 + rR),
    )


def load_plant_params(path: str | Path | None = None) -> PlantParams:
    """Load, validate and resolve a plant TOML file (default config/plant.toml)."""
    p = Path(path) if path is not None else DEFAULT_PLANT_CONFIG
    doc = load_toml(p)
    pf = from_table(PlantFile, doc, str(p))
    g = pf.geometry
    if g.track == "rail" and math.isfinite(g.rR):
        raise ConfigError(f"{p}: [geometry] track = 'rail' takes no finite 'rR' (got {g.rR})")
    if g.track == "roller" and not math.isfinite(g.rR):
        raise ConfigError(f"{p}: [geometry] track = 'roller' needs the roller radius 'rR'")
    try:
        return resolve(
            name=pf.name, track=g.track, M=pf.inertia.M, m=pf.inertia.m, B=pf.inertia.B,
            C=pf.inertia.C, k=pf.inertia.k, d=g.d, f=g.f, r0=g.r0, rR=g.rR, e=g.e,
            g=pf.contact.g, mu=pf.contact.mu, E=pf.material.E, nu=pf.material.nu,
            crown_radius=g.crown_radius,
        )
    except ValueError as exc:
        raise ConfigError(f"{p}: {exc}") from exc
