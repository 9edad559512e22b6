"""Bond laws: force, tangent, history, energy; against closed forms and finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from pdcouple.errors import MaterialError
from pdcouple.laws import PMB, Bilinear, BondState, pmb_fracture_energy
from pdcouple.material import critical_stretch

S0 = 1e-3


def state(n, smax=None, no_fail=None):
    st = BondState.intact(n)
    if smax is not None:
        st.smax[:] = smax
    if no_fail is not None:
        st.no_fail[:] = no_fail
    return st


def test_pmb_force_and_breaking():
    law = PMB(S0)
    s = np.array([-5e-3, 0.5e-3, 0.999e-3, 1.001e-3, 4e-3])
    st = state(len(s), no_fail=[False, False, False, False, True])
    phi, dphi = law.evaluate(s, st)
    assert np.array_equal(phi, s) and np.array_equal(dphi, np.ones(5))
    new = law.commit(s, st)
    # only tension above s0 breaks; compression never; no-fail never
    assert new.tolist() == [False, False, False, True, False]
    phi, dphi = law.evaluate(s, st)
    assert phi[3] == 0.0 and dphi[3] == 0.0 and phi[4] == s[4]
    # broken for good, even back in compression
    assert law.commit(-np.abs(s), st).sum() == 0 and st.broken[3]
    # a bond breaks when its stretch exceeds s0, not at s0 (the critical stretch is reached)
    assert not law.commit(np.array([S0]), state(1)).any()


def test_pmb_sequential_breaks_only_the_worst():
    law = PMB(S0)
    s = np.array([1.2e-3, 1.5e-3, 1.5e-3, 1.1e-3])
    st = state(4)
    worst = law.excess(s, st).max()
    new = law.commit(s, st, min_ratio=worst)
    assert new.tolist() == [False, True, True, False]  # both directions of the worst pair


def test_bilinear_branches_and_tangent():
    law = Bilinear(S0, 3.0)
    sc = law.sc
    s = np.linspace(0.0, 1.2 * sc, 241)
    st = state(len(s))
    phi, dphi = law.evaluate(s, st)
    expect = np.where(s <= S0, s, np.where(s < sc, S0 * (sc - s) / (sc - S0), 0.0))
    assert np.allclose(phi, expect, rtol=0, atol=1e-15)
    # exact tangent: finite differences of phi on every branch (away from the kinks)
    h = 1e-9
    fd = (law.evaluate(s + h, st)[0] - law.evaluate(s - h, st)[0]) / (2 * h)
    away = (np.abs(s - S0) > 2 * h) & (np.abs(s - sc) > 2 * h)
    assert np.allclose(dphi[away], fd[away], rtol=1e-6, atol=1e-9)
    assert np.isclose(dphi[(s > S0) & (s < sc)][0], -S0 / (sc - S0))


def test_bilinear_softening_tangent_is_exactly_constant():
    # The low-rank solver (pdcouple.solvers) takes every bond whose tangent differs, to the
    # bit, from the factorised one as a new column: round-off noise on the softening branch
    # made every softening bond a column at every Newton iteration.
    law = Bilinear(S0, 21.5)
    rng = np.random.default_rng(0)
    s = np.sort(rng.uniform(1.01 * S0, 0.99 * law.sc, 5000))
    st = state(len(s), smax=rng.uniform(0, 1, len(s)) * s)
    _, dphi = law.evaluate(s, st)
    assert np.all(dphi == -S0 / (law.sc - S0))


def test_bilinear_kink_takes_the_loading_side():
    # A rebuilt problem (a grown PD zone) starts where the history was just committed: s = smax.
    law = Bilinear(S0, 3.0)
    smax = np.array([2e-3, 2e-3, 0.5e-3])
    st = state(3, smax=smax)
    s = np.array([2e-3, 1.9e-3, 0.5e-3])  # on the envelope; unloading; elastic (smax < s0)
    phi, dphi = law.evaluate(s, st)
    d = law.damage(smax)
    assert np.allclose(phi, (1 - d) * s)  # the force is continuous at the kink
    assert dphi[0] == -S0 / (law.sc - S0) and np.isclose(dphi[1], 1 - d[1]) and dphi[2] == 1.0
    _, frozen = law.evaluate(s, st, frozen=True)  # the secant solves keep the secant
    assert np.isclose(frozen[0], 1 - d[0])


@pytest.mark.parametrize("rate", [0.05, 0.5])
def test_bilinear_relaxed_tangent_matches_finite_differences(rate):
    law = Bilinear(S0, 3.0)
    s = np.linspace(1.2 * S0, 0.9 * law.sc, 50)
    st = state(len(s), smax=0.5 * s)
    phi, dphi = law.evaluate(s, st, rate=rate)
    h = 1e-10
    fd = (law.evaluate(s + h, st, rate=rate)[0] - law.evaluate(s - h, st, rate=rate)[0]) / (2 * h)
    soft = st.smax + rate * (s - st.smax) > S0
    assert soft.sum() > 10
    assert np.allclose(dphi, fd, rtol=1e-6, atol=1e-9)


def test_bilinear_secant_unloading_and_irreversibility():
    law = Bilinear(S0, 3.0)
    smax = 2e-3
    st = state(1)
    law.commit(np.array([smax]), st)
    d = (smax - S0) / smax * law.sc / (law.sc - S0)
    assert np.isclose(st.damage[0], d)
    for s in (1.5e-3, 0.2e-3, -1e-3):
        phi, dphi = law.evaluate(np.array([s]), st)
        assert np.isclose(phi[0], (1 - d) * s) and np.isclose(dphi[0], 1 - d)
    # reloading to smax meets the softening branch continuously
    phi, _ = law.evaluate(np.array([smax]), st)
    assert np.isclose(phi[0], S0 * (law.sc - smax) / (law.sc - S0))
    law.commit(np.array([1e-4]), st)  # unloading never heals
    assert st.smax[0] == smax and np.isclose(st.damage[0], d)
    law.commit(np.array([law.sc]), st)
    assert st.broken[0] and law.evaluate(np.array([1e-4]), st)[0][0] == 0.0


def test_bilinear_frozen_is_the_secant_of_the_history():
    law = Bilinear(S0, 3.0)
    st = state(3, smax=[0.0, 1.5e-3, 2.5e-3])
    s = np.array([2e-3, 2e-3, 2e-3])
    phi, dphi = law.evaluate(s, st, frozen=True)
    d = law.damage(st.smax)
    assert np.allclose(phi, (1 - d) * s) and np.allclose(dphi, 1 - d)


@pytest.mark.parametrize("frozen, rate", [(False, 1.0), (False, 0.3), (True, 1.0)])
def test_bilinear_linear_bonds_skipped_exactly(frozen, rate):
    """evaluate() computes only bonds past s0 (now or in their history): the others get what the
    formulas give them, phi = s and tangent 1, to the last bit."""
    law = Bilinear(1e-3, 4.0)
    rng = np.random.default_rng(7)
    n = 4000
    st = BondState(
        smax=np.where(rng.random(n) < 0.5, 0.0, rng.uniform(0, 5e-3, n)),
        broken=rng.random(n) < 0.05,
        no_fail=rng.random(n) < 0.1,
        damage=np.zeros(n),
    )
    s = rng.uniform(-2e-3, 6e-3, n)
    s[:50] = st.smax[:50]  # the kink at s = smax
    phi, dphi = law.evaluate(s, st, frozen, rate)
    every = law._softening(s, st.smax, st.broken, st.no_fail, 0.0 if frozen else rate)
    assert np.array_equal(phi, every[0]) and np.array_equal(dphi, every[1])
    cold = ~st.broken & (st.smax <= law.s0) & (s <= law.s0)
    assert 500 < cold.sum() < n - 500  # both paths taken
    assert np.array_equal(phi[cold], s[cold]) and np.all(dphi[cold] == 1.0)


def test_bilinear_energy_is_k_r_times_pmb():
    law = Bilinear(S0, 4.0)
    s = np.linspace(0, law.sc, 200001)
    phi, _ = law.evaluate(s, state(len(s)))
    area = np.trapz(phi, s)
    assert np.isclose(area, 4.0 * 0.5 * S0**2, rtol=1e-6)


@pytest.mark.parametrize("plane", ["stress", "strain"])
def test_fracture_energy_roundtrip(plane):
    E, delta, G0 = 25.85e9, 0.015, 3.0
    s0 = critical_stretch(G0, E, delta, plane)
    assert np.isclose(pmb_fracture_energy(s0, E, delta, plane), G0)
    law = Bilinear.from_fracture_energy(s0, 65.0, E, delta, plane)
    assert np.isclose(law.k_r, 65.0 / G0)


@pytest.mark.parametrize(
    "args, what",
    [
        ((1e-4, 25.85e9, 0.015, "plane stress"), "plane = 'plane stress' is not one of 'stress', 'strain'"),
        ((1e-4, -1.0, 0.015, "stress"), "E"),
        ((1e-4, 25.85e9, 0.0, "strain"), "horizon"),
    ],
)
def test_fracture_energy_names_a_bad_argument(args, what):
    """A misspelt plane once gave the plane-strain energy silently (k_r 21.9 instead of 23.4)."""
    with pytest.raises(ValueError, match=what):
        pmb_fracture_energy(*args)
    with pytest.raises(ValueError, match=what):
        Bilinear.from_fracture_energy(args[0], 65.0, *args[1:])


def test_bilinear_rejects_bad_parameters():
    with pytest.raises(ValueError, match="k_r"):
        Bilinear(S0, 1.0)
    with pytest.raises(ValueError, match="s0"):
        Bilinear(-1.0, 3.0)
    with pytest.raises(ValueError, match="G_F"):
        Bilinear.from_fracture_energy(S0, 0.0, 1e9, 0.01, "stress")
    with pytest.raises(ValueError, match=r"sc = k_r s0 = 1e\+308 \* 10.0 is not a finite number"):
        Bilinear(10.0, 1e308)  # each finite, the final stretch not (damage NaN before)


# --- the constants from their defining integrals (mutation review: a plane-strain micromodulus
# of 45 instead of 48, or a critical stretch changed with pmb_fracture_energy, passed the suite) ---
def _lame(E: float, nu: float, plane: str) -> tuple[float, float]:
    """(lambda, mu) of 2D elasticity, written out here (not pdcouple's plane_lame)."""
    mu = E / (2.0 * (1.0 + nu))
    lam = E * nu / (1.0 - nu**2) if plane == "stress" else E * nu / ((1.0 + nu) * (1.0 - 2.0 * nu))
    return lam, mu


@pytest.mark.parametrize("plane, nu", [("stress", 1.0 / 3.0), ("strain", 0.25)])
@pytest.mark.parametrize("a, b", [(1.0, 1.0), (1.0, 0.0)], ids=["equibiaxial", "uniaxial strain"])
def test_micromodulus_gives_the_continuum_energy(plane, nu, a, b):
    """u = eps (a x, b y): the bond stretch is s = eps (a cos^2 + b sin^2), and the PD energy
    density W = 1/4 c h int_H s^2 |xi| dA (quadrature over the disc) equals the classical
    1/2 [lambda (a + b)^2 + 2 mu (a^2 + b^2)] eps^2 with PD's nu, for two strain states."""
    from scipy import integrate

    from pdcouple.material import micromodulus

    E, delta, h, eps = 7.0e10, 0.003, 0.7, 1e-4
    c = micromodulus(E, delta, h, plane)
    s2 = lambda r, t: (eps * (a * np.cos(t) ** 2 + b * np.sin(t) ** 2)) ** 2 * r * r  # noqa: E731
    integral, _ = integrate.dblquad(s2, 0.0, 2.0 * np.pi, 0.0, delta, epsabs=0.0, epsrel=1e-12)
    lam, mu = _lame(E, nu, plane)
    W_classical = 0.5 * (lam * (a + b) ** 2 + 2.0 * mu * (a * a + b * b)) * eps**2
    assert 0.25 * c * h * integral == pytest.approx(W_classical, rel=1e-10)


@pytest.mark.parametrize("plane", ["stress", "strain"])
def test_critical_stretch_gives_the_fracture_energy(plane):
    """G0 = the energy of the bonds crossing a unit area of crack, broken at s0:
    G0 = c s0^2 h int_0^delta int_z^delta xi^2 arccos(z / xi) dxi dz (Silling and Askari), by
    quadrature, not pdcouple's pmb_fracture_energy."""
    from scipy import integrate

    from pdcouple.material import micromodulus

    E, delta, h, G0 = 25.85e9, 0.015, 0.1, 65.0
    s0 = critical_stretch(G0, E, delta, plane)
    integral, _ = integrate.dblquad(
        lambda xi, z: xi * xi * np.arccos(z / xi), 0.0, delta, lambda z: z, delta, epsabs=0.0, epsrel=1e-12
    )
    assert micromodulus(E, delta, h, plane) * s0**2 * h * integral == pytest.approx(G0, rel=1e-8)
    assert pmb_fracture_energy(s0, E, delta, plane) == pytest.approx(G0, rel=1e-12)


@pytest.mark.parametrize("m", [2.0, 3.0, 4.0])
def test_moment_correction_matches_the_fourth_moments_of_the_disc(m):
    """With the correction, the template's sums of g beta L e_x^4 and g beta L e_x^2 e_y^2 are the
    disc's integrals of |xi| cos^4 and |xi| cos^2 sin^2 (dx = 1): pi m^3 / 4 and pi m^3 / 12."""
    from pdcouple.family import Template

    t = Template.make(m, "exact", correct=True)
    w = t.factor * t.beta * t.length
    ex, ey = t.direction.T
    assert w @ ex**4 == pytest.approx(np.pi * m**3 / 4.0, rel=1e-12)
    assert w @ (ex**2 * ey**2) == pytest.approx(np.pi * m**3 / 12.0, rel=1e-12)
    plain = Template.make(m, "exact")
    assert plain.beta @ (plain.length * ex**4) != pytest.approx(np.pi * m**3 / 4.0, rel=1e-3)  # it corrects


def test_a_fracture_energy_below_the_brittle_one_is_named():
    """G_F below G0(s0) said "parameter k_r = 0.5 must be ... > 1", a k_r the caller never gave."""
    G0 = pmb_fracture_energy(1e-4, 25.85e9, 0.015, "stress")
    with pytest.raises(MaterialError, match=r"parameter G_F = 1\.0 must exceed the brittle \(PMB\) fracture"):
        Bilinear.from_fracture_energy(1e-4, 1.0, 25.85e9, 0.015, "stress")
    assert Bilinear.from_fracture_energy(1e-4, 2 * G0, 25.85e9, 0.015, "stress").k_r == pytest.approx(2.0)
