"""The plant parameter set: derivations and validation errors."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from roller_rig.plant.hertz import hertz_ellipse
from roller_rig.plant.kalker import kalker_coefficients
from roller_rig.plant.params import DEFAULT_PLANT_CONFIG, load_plant_params
from roller_rig.rig.config import CONFIG_DIR
from roller_rig.rig.errors import ConfigError


def test_default_set_resolves_with_paper_relations() -> None:
    p = load_plant_params()
    assert p.m > 2.0 * p.M  # paper, section 3.3
    assert p.f == pytest.approx(1.435 / 5)
    assert p.G == pytest.approx(p.E / (2 * (1 + p.nu)))
    assert p.F_N == pytest.approx((2 * p.m + p.M) * p.g / 4)
    ab = p.a * p.b
    assert p.c11 == pytest.approx(ab * p.G * p.C11)
    assert p.c22 == pytest.approx(ab * p.G * p.C22)
    assert p.c23 == pytest.approx(ab**1.5 * p.G * p.C23)
    assert p.Gamma == pytest.approx(p.d / (p.f / 2 - p.r0 * p.d))
    assert p.zeta == pytest.approx(1 + p.Gamma * p.r0)
    assert p.eta == pytest.approx(1 + p.Gamma * p.r_bar)
    assert p.inv_r0_rR == pytest.approx(1 / (p.r0 + p.rR))


def test_hertz_circular_limit_and_ratio() -> None:
    # equal curvatures: circle of radius (3 F R / (4 E*))^(1/3), R = 1/(A+B)
    E, nu, F = 2.1e11, 0.3, 1000.0
    c = hertz_ellipse(F, 5.0, 5.0, E, nu)
    Es = E / (2 * (1 - nu**2))
    assert c.a == pytest.approx((3 * F * 0.1 / (4 * Es)) ** (1 / 3))
    # continuity at the circular limit
    c2 = hertz_ellipse(F, 5.0, 5.0 * (1 + 1e-9), E, nu)
    assert c2.a == pytest.approx(c.a, rel=1e-6)
    # the longer semi-axis lies along the direction of smaller relative curvature
    e = hertz_ellipse(F, 2.0, 20.0, E, nu)
    assert e.a > e.b
    e2 = hertz_ellipse(F, 20.0, 2.0, E, nu)
    assert e2.b == pytest.approx(e.a) and e2.a == pytest.approx(e.b)
    # ab scales with F^(2/3)
    e8 = hertz_ellipse(8 * F, 2.0, 20.0, E, nu)
    assert e8.a * e8.b == pytest.approx(4 * e.a * e.b, rel=1e-9)


def test_kalker_table_points_and_interpolation() -> None:
    k = kalker_coefficients(1.0, 0.25)
    assert (k.C11, k.C22, k.C23) == pytest.approx((4.12, 3.67, 1.47))
    k = kalker_coefficients(0.5, 0.0)
    assert (k.C11, k.C22, k.C23) == pytest.approx((2.88, 2.88, 0.827))
    k = kalker_coefficients(2.0, 0.5)  # b/a = 0.5
    assert (k.C11, k.C22, k.C23) == pytest.approx((6.11, 5.56, 2.96))
    mid = kalker_coefficients(1.0, 0.375)
    assert mid.C11 == pytest.approx((4.12 + 5.20) / 2)
    with pytest.raises(ValueError, match="a/b"):
        kalker_coefficients(20.0, 0.3)


def test_ngt_full_scale_set_loads() -> None:
    p = load_plant_params(CONFIG_DIR / "plant-ngt.toml")
    assert p.track == "rail" and math.isinf(p.rR) and p.inv_r0_rR == 0.0
    assert p.e == 14.0 and p.f == 1.435
    assert p.M > p.m  # full scale: the mass ratio is vice versa (paper, section 3.3)


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "plant.toml"
    f.write_text(text)
    return f


def _default_text() -> str:
    return DEFAULT_PLANT_CONFIG.read_text()


def test_unknown_key_is_refused_naming_key_and_file(tmp_path: Path) -> None:
    f = _write(tmp_path, _default_text().replace("[inertia]", "[inertia]\nmass_typo = 3.0"))
    with pytest.raises(ConfigError, match=r"plant\.toml.*unknown key.*'mass_typo'"):
        load_plant_params(f)


def test_missing_key_is_refused(tmp_path: Path) -> None:
    text = "\n".join(ln for ln in _default_text().splitlines() if not ln.startswith("B ="))
    with pytest.raises(ConfigError, match=r"plant\.toml.*missing key 'B'"):
        load_plant_params(_write(tmp_path, text))


def test_negative_mass_is_refused(tmp_path: Path) -> None:
    text = _default_text().replace("M = 18.0", "M = -18.0")
    with pytest.raises(ConfigError, match=r"plant\.toml.*'M' = -18.0 kg is out of range"):
        load_plant_params(_write(tmp_path, text))


def test_conicity_out_of_range_is_refused(tmp_path: Path) -> None:
    text = _default_text().replace("d = 0.025", "d = 0.5")
    with pytest.raises(ConfigError, match=r"'d' = 0.5 rad is out of range"):
        load_plant_params(_write(tmp_path, text))


def test_missing_file_and_bad_toml(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="file not found"):
        load_plant_params(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_plant_params(_write(tmp_path, "[geometry\nf = 1"))


def test_rail_with_finite_roller_radius_is_refused(tmp_path: Path) -> None:
    text = _default_text().replace('track = "roller"', 'track = "rail"')
    with pytest.raises(ConfigError, match="track = 'rail' takes no finite 'rR'"):
        load_plant_params(_write(tmp_path, text))
