"""Bond laws with history: PMB (brittle), bilinear softening, and the elastic limit.

A law maps the (linearised) bond stretch s and the bond history to a force
factor phi(s) and its derivative: the bond force is ``k L phi e`` with
``k = c beta V_i V_j / L``, so ``phi = s`` is the intact elastic bond.

PMB (prototype microelastic brittle):
    phi = s while intact; a bond breaks for good when s exceeds s0 (tension
    only), checked after each converged solve.

Bilinear softening (critical stretch s0, final stretch sc = k_r s0):
    elastic up to s0, then phi = s0 (sc - s) / (sc - s0) down to zero at sc.
    History is the largest stretch reached, smax; damage
    d = (smax - s0) / smax * sc / (sc - s0) in [0, 1]; unloading and reloading
    follow the secant phi = (1 - d) s; broken (phi = 0) once smax >= sc.
    Tangent on the softening branch: dphi/ds = -s0 / (sc - s0).
    Fracture energy: the area under the law is k_r times that of PMB with the
    same s0, so with s0 from G0 the total fracture energy is G_F = k_r G0, and
    conversely k_r = G_F / G0(s0) when s0 and G_F are given
    (G0(s0) = 9 E delta s0^2 / (4 pi) in plane stress, 12 E delta s0^2 / (5 pi) in plane strain).

A law of one's own is any object with the members of :class:`BondLaw` (a protocol: no base
class to derive from); :func:`check_law` names what one lacks when a problem is made.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np

from .errors import MaterialError, check_positive, choose, is_finite_number
from .material import PLANES


@dataclass
class BondState:
    """History of every local bond.

    Attributes:
        smax: largest stretch reached in a converged state.
        broken: bond carries no force, for good.
        no_fail: bond never breaks (near clamps and imposed displacements).
    """

    smax: np.ndarray
    broken: np.ndarray
    no_fail: np.ndarray
    damage: np.ndarray = field(default=None)

    @classmethod
    def intact(cls, n: int) -> BondState:
        return cls(np.zeros(n), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n))

    def copy(self) -> BondState:
        return BondState(self.smax.copy(), self.broken.copy(), self.no_fail.copy(), self.damage.copy())

    def arrays(self) -> dict[str, np.ndarray]:
        return {"smax": self.smax, "broken": self.broken, "no_fail": self.no_fail, "damage": self.damage}


@runtime_checkable
class BondLaw(Protocol):
    """What :class:`~pdcouple.nonlinear.DamageProblem` asks of a bond law (PMB, Bilinear, yours).

    Arrays are per local bond: ``s`` the linearised stretch, ``state`` the
    :class:`BondState` (read ``smax``, ``broken``, ``no_fail``; ``commit`` keeps them and
    ``damage``, the bond's damage in [0, 1] that node damage and the pictures show).
    Bonds with ``state.no_fail`` must never weaken; broken ones carry nothing.

    Attributes:
        name: the law's label (summary, checkpoint); it selects nothing.
        smooth: phi(s) has no kink within a solve (history changes only at commit): Newton
            takes full steps. ``False`` (softening): line search ``cp``, optional secant
            fallback, and when the smallest step fails, damage relaxation through
            :meth:`advance` and ``evaluate``'s ``rate``.
        brittle: bonds break at once in :meth:`commit` (PMB): each load step breaks
            and solves again in rounds until none breaks; :meth:`excess` picks the worst
            bond for ``StepControl(sequential=True)``.

    Optional: ``check_model(model)``, called when a problem is made, to refuse a model the
    law's parameters do not fit (``Bilinear`` fitted to another horizon or plane).
    """

    name: str
    smooth: bool
    brittle: bool

    def evaluate(self, s: np.ndarray, state: BondState, rate: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Force factor phi (bond force k L phi) and its exact derivative dphi/ds, per bond.

        Within a solve the damage follows the larger of ``state.smax`` and s; with ``rate``
        < 1 (relaxation, softening laws only) the history moves that fraction of the way,
        t = smax + rate (s - smax). Newton converges quadratically only if dphi is phi's
        derivative (``-pdcouple_snes_test_jacobian`` checks it away from kinks).
        """
        ...

    def commit(self, s: np.ndarray, state: BondState, min_ratio: float = 1.0) -> np.ndarray:
        """Record a converged state in ``state``; return the bonds broken now (bool array).

        ``min_ratio``: brittle laws break only bonds whose :meth:`excess` reaches it.
        """
        ...

    def parameters(self) -> dict:
        """The law's parameters, ``{"law": name, ...}`` (summary and restart fingerprint)."""
        ...


# members that only some laws need: brittle ones pick the worst bond, softening ones relax
_BRITTLE_MEMBERS = ("excess",)  # excess(s, state): s / s0 of the bonds that would break, else 0
_SOFTENING_MEMBERS = ("advance",)  # advance(s, state, rate): move smax the fraction rate towards s


def check_law(law) -> None:
    """Refuse a law that lacks a member :class:`BondLaw` needs, naming every missing one.

    Raises:
        MaterialError: on every rank (the same law everywhere), before any collective call.
    """
    need = ["name", "smooth", "brittle", "evaluate", "commit", "parameters"]
    if getattr(law, "brittle", False):
        need += _BRITTLE_MEMBERS
    if not getattr(law, "smooth", True):
        need += _SOFTENING_MEMBERS
    missing = [m for m in need if not hasattr(law, m)]
    if missing:
        raise MaterialError(
            f"bond law {type(law).__name__} lacks {', '.join(missing)}: a law needs the members of "
            "pdcouple.laws.BondLaw (name, smooth, brittle, evaluate, commit, parameters; excess when "
            "brittle, advance when not smooth)"
        )


def first_evaluation(law, s: np.ndarray, state: BondState, rate: float) -> tuple[object, str | None]:
    """``law.evaluate`` of a problem's first evaluation and why it is refused (None: it is not).

    A failure is caught and named rather than raised: the caller raises it on every rank.
    """
    try:
        out = law.evaluate(s, state, rate=rate)
    except Exception as err:  # noqa: BLE001 - the law's own failure, named with its call
        return None, f"bond law {type(law).__name__}: evaluate(s, state, rate=1.0) failed: {err!r}"
    return out, evaluate_error(law, out, len(s))


def evaluate_error(law, out, n: int) -> str | None:
    """Why `out`, what ``law.evaluate`` returned for `n` local bonds, is not (phi, dphi), or None.

    Checked on a problem's first evaluation (a law returning phi alone failed inside the solve as
    "too many values to unpack", fresh user), on the real bonds: a test call on made-up ones
    refused laws with per-bond parameters and sized a law's own state wrongly (review).

    Args:
        law: the bond law.
        out: what its ``evaluate`` returned.
        n: the number of local bonds it was given.
    """
    if isinstance(out, tuple | list) and len(out) == 2 and all(np.shape(a) == (n,) for a in out):
        if all(np.all(np.isfinite(np.asarray(a, dtype=float))) for a in out):
            return None
        return f"bond law {type(law).__name__}: evaluate(s, state, rate=1.0) gave values that are not finite"
    return (
        f"bond law {type(law).__name__}: evaluate(s, state, rate=1.0) must return (phi, dphi), two "
        f"arrays of one value per bond; it returned {_describe(out)}"
    )


def breaks_error(law, new, n: int) -> str | None:
    """Why `new`, what ``law.commit`` returned for `n` local bonds, is not their breaks, or None.

    A commit returning None counted every bond as broken in the curve's new_broken (fresh user).

    Args:
        law: the bond law.
        new: what its ``commit`` returned (a bool array of `n` is right).
        n: the number of local bonds.
    """
    if isinstance(new, np.ndarray) and new.dtype == bool and new.shape == (n,):
        return None
    bools = isinstance(new, np.ndarray) and new.dtype == bool
    what = "another number of them" if bools else _describe(new)
    return (
        f"bond law {type(law).__name__}: commit must return the bonds broken now, a bool array with "
        f"one value per bond; it returned {what}"
    )


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape} and dtype {value.dtype}"
    if isinstance(value, tuple | list):
        return f"a {type(value).__name__} of {len(value)}: " + ", ".join(_describe(v) for v in value)
    return repr(value) if value is None or np.isscalar(value) else f"a {type(value).__name__}"


class Elastic:
    """Linear bonds that never break (the linear coupled model); those cut by an initial crack
    carry nothing."""

    name = "elastic"
    smooth = True
    brittle = False

    def evaluate(
        self, s, state: BondState, frozen: bool = False, rate: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Force factor s and tangent 1 of every bond but the broken ones, 0 of those (cut by an
        initial crack: they were taken as intact); the arguments are the other laws'."""
        intact = (~state.broken).astype(float)
        return s * intact, intact

    def loading(self, s: np.ndarray, state: BondState) -> np.ndarray:
        return np.zeros(len(s), bool)

    def commit(self, s: np.ndarray, state: BondState, min_ratio: float = 1.0) -> np.ndarray:
        return np.zeros(len(s), bool)

    def excess(self, s: np.ndarray, state: BondState) -> np.ndarray:
        """No bond ever breaks: zeros."""
        return np.zeros(len(s))

    def parameters(self) -> dict:
        return {"law": self.name}


@dataclass
class PMB:
    """Prototype microelastic brittle bonds: elastic until s0, then broken for good.

    Args:
        s0: critical stretch (use :func:`pdcouple.critical_stretch` from G0).
        name: the law's label in summaries and checkpoints (it selects nothing).
    """

    s0: float
    name: str = "pmb"
    smooth = True
    brittle = True

    def __post_init__(self):
        check_positive("s0 (critical stretch)", self.s0)

    def evaluate(
        self, s, state: BondState, frozen: bool = False, rate: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Force factor s and tangent 1 of the intact bonds, 0 of the broken ones (brittle: a bond
        breaks in :meth:`commit`, not here; `frozen` and `rate` are the softening law's)."""
        intact = (~state.broken).astype(float)
        return s * intact, intact

    def loading(self, s: np.ndarray, state: BondState) -> np.ndarray:
        """Bonds that the current state would break."""
        return self.excess(s, state) > 0

    def commit(self, s: np.ndarray, state: BondState, min_ratio: float = 1.0) -> np.ndarray:
        """Break the over-stretched bonds of a converged state; returns the new breaks.

        Args:
            min_ratio: break only bonds with s / s0 >= min_ratio (the global
                maximum for the sequentially linear scheme).
        """
        ratio = self.excess(s, state)
        over = (ratio > 0) & (ratio >= min_ratio)
        state.smax[:] = np.maximum(state.smax, s)
        state.broken |= over
        state.damage[:] = state.broken
        return over

    def excess(self, s: np.ndarray, state: BondState) -> np.ndarray:
        """s / s0 of the bonds that would break (0 elsewhere), to pick the worst globally."""
        over = (s > self.s0) & ~state.broken & ~state.no_fail
        return np.where(over, s / self.s0, 0.0)

    def parameters(self) -> dict:
        return {"law": self.name, "s0": self.s0}


@dataclass
class Bilinear:
    """Bilinear softening bonds with irreversible damage and secant unloading.

    Args:
        s0: critical stretch (end of the elastic branch).
        k_r: sc / s0 > 1 (final stretch over critical stretch).
        name: the law's label in summaries and checkpoints (it selects nothing).
        fitted_to: (horizon, plane) that k_r was derived for (set by
            :meth:`from_fracture_energy`; a model with others is refused).
    """

    s0: float
    k_r: float
    name: str = "bilinear"
    # (horizon, plane) of the G0 that k_r was derived from (from_fracture_energy): checked against
    # the model's (a plane-stress G0 on a plane-strain model is 6 % off, accepted silently: fresh user)
    fitted_to: tuple | None = field(default=None, compare=False, repr=False)
    smooth = False
    brittle = False

    def __post_init__(self):
        check_positive("s0 (critical stretch)", self.s0)
        if not (is_finite_number(self.k_r) and self.k_r > 1.0):
            raise MaterialError(f"parameter k_r = {self.k_r!r} must be a finite number > 1 (sc = k_r s0)")
        if not math.isfinite(self.k_r * self.s0):
            raise MaterialError(f"sc = k_r s0 = {self.k_r!r} * {self.s0!r} is not a finite number")

    @classmethod
    def from_fracture_energy(cls, s0: float, G_F: float, E: float, horizon: float, plane: str) -> Bilinear:
        """Bilinear law whose total fracture energy is G_F (sc from the area under the law).

        Args:
            s0: critical stretch.
            G_F: total fracture energy (J/m^2), more than the PMB energy of s0.
            E: Young's modulus.
            horizon: delta of the model the law is for (``model.horizon``).
            plane: ``"stress"`` or ``"strain"`` (``model.plane``).
        """
        check_positive("G_F (fracture energy)", G_F)
        G0 = pmb_fracture_energy(s0, E, horizon, plane)
        if not G_F > G0:  # k_r = G_F / G0 would be <= 1 (a value the caller never gave)
            raise MaterialError(
                f"parameter G_F = {G_F!r} must exceed the brittle (PMB) fracture energy of s0, "
                f"{G0:.6g} J/m^2 here: the bilinear law's k_r = G_F / G0 must be > 1"
            )
        return cls(s0, G_F / G0, fitted_to=(float(horizon), plane))

    def check_model(self, model) -> None:
        """Refuse a model whose horizon or plane differs from the one k_r was derived for."""
        if self.fitted_to is None:
            return
        horizon, plane = self.fitted_to
        if plane != model.plane or not math.isclose(horizon, model.horizon, rel_tol=1e-9):
            raise MaterialError(
                f"the bilinear law's k_r = {self.k_r:.6g} comes from G_F for horizon {horizon:g} "
                f"{model.length_unit}, plane "
                f"{plane!r}, but the model has horizon {model.horizon:g} {model.length_unit}, plane "
                f"{model.plane!r}: pass "
                "model.horizon and model.plane to Bilinear.from_fracture_energy"
            )

    @property
    def sc(self) -> float:
        return self.k_r * self.s0

    def damage(self, smax: np.ndarray) -> np.ndarray:
        s0, sc = self.s0, self.sc
        with np.errstate(divide="ignore", invalid="ignore"):
            d = (smax - s0) / smax * sc / (sc - s0)
        return np.where(smax <= s0, 0.0, np.where(smax >= sc, 1.0, d))

    def evaluate(
        self, s: np.ndarray, state: BondState, frozen: bool = False, rate: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray]:
        """Force factor and tangent.

        Args:
            frozen: keep the damage of the history (the secant, linear).
            rate: history moves only this fraction of the way to a larger stretch,
                t = smax + rate (s - smax) (pseudo-time relaxation; 1 = the law).
        """
        # A bond below s0 whose history never passed it is linear (phi = s, tangent 1, exactly
        # what the formulas give): most bonds are, so the rest is evaluated on them alone.
        phi, dphi = s.copy(), np.ones_like(s)
        hot = np.flatnonzero(state.broken | (state.smax > self.s0) | (s > self.s0))
        if len(hot):
            phi[hot], dphi[hot] = self._softening(
                s[hot], state.smax[hot], state.broken[hot], state.no_fail[hot], 0.0 if frozen else rate
            )
        return phi, dphi

    def _softening(self, s, smax, broken, no_fail, rate: float) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`evaluate` of bonds given by their arrays (stretch, history, broken, no-fail)."""
        s0, sc = self.s0, self.sc
        grows = ~no_fail & (s > smax) & (rate > 0)
        trial = np.where(grows, s if rate == 1.0 else smax + rate * (s - smax), smax)
        d = self.damage(trial)
        phi = (1.0 - d) * s
        # d(phi)/ds = (1 - d(t)) - s d'(t) dt/ds with d'(t) = s0 sc / (t^2 (sc - s0)) between s0 and sc,
        # = s0 / (sc - s0) (sc smax (1 - rate) / t^2 - 1): in closed form, so that the softening tangent
        # is exactly -s0 / (sc - s0) at rate 1 (round-off noise in it would make every softening bond
        # a new low-rank column at every Newton iteration, see pdcouple.solvers).
        # At s = smax exactly (the state a rebuilt problem starts from: the history was just committed
        # at these stretches) phi has a kink: take its loading side, as a continued loading would.
        loading = ~no_fail & (s >= smax) & (rate > 0)
        active = loading & (trial > s0) & (trial < sc)
        with np.errstate(divide="ignore", invalid="ignore"):
            soft = s0 / (sc - s0) * (sc * smax * (1.0 - rate) / trial**2 - 1.0)
        dphi = np.where(active, soft, 1.0 - d)
        dead = broken | (grows & (trial >= sc))
        return np.where(dead, 0.0, phi), np.where(dead, 0.0, dphi)

    def advance(self, s: np.ndarray, state: BondState, rate: float) -> np.ndarray:
        """Move the history the fraction `rate` towards the stretches s; returns new breaks."""
        grows = ~state.no_fail & ~state.broken & (s > state.smax)
        new = np.where(grows, state.smax + rate * (s - state.smax), state.smax)
        before = state.broken.copy()
        self.set_history(state, new)
        return state.broken & ~before

    def loading(self, s: np.ndarray, state: BondState) -> np.ndarray:
        """Bonds stretched past their history on the damaging side (beyond round-off)."""
        tol = 1e-9 * self.s0
        return ~state.broken & ~state.no_fail & (s > self.s0 + tol) & (s > state.smax + tol)

    def excess(self, s: np.ndarray, state: BondState) -> np.ndarray:
        """Zeros: softening bonds lose their force gradually, none breaks at once."""
        return np.zeros(len(s))

    def commit(self, s: np.ndarray, state: BondState, min_ratio: float = 1.0) -> np.ndarray:
        """Record the history of a converged state; returns the bonds broken now."""
        grow = ~state.no_fail
        state.smax[:] = np.where(grow, np.maximum(state.smax, s), state.smax)
        new = grow & ~state.broken & (state.smax >= self.sc)
        state.broken |= new
        state.damage[:] = np.where(state.broken, 1.0, self.damage(state.smax) * grow)
        return new

    def set_history(self, state: BondState, smax: np.ndarray) -> None:
        """Set the largest stretches (damage relaxation), breaking bonds past sc."""
        grow = ~state.no_fail & ~state.broken
        state.smax[:] = np.where(grow, smax, state.smax)
        state.broken |= grow & (state.smax >= self.sc)
        state.damage[:] = np.where(state.broken, 1.0, self.damage(state.smax) * ~state.no_fail)

    def parameters(self) -> dict:
        return {"law": self.name, "s0": self.s0, "k_r": self.k_r, "sc": self.sc}


def pmb_fracture_energy(s0: float, E: float, horizon: float, plane: str) -> float:
    """G0 that gives critical stretch s0 (inverse of :func:`pdcouple.critical_stretch`)."""
    check_positive("s0 (critical stretch)", s0)
    check_positive("E", E)
    check_positive("horizon", horizon)
    if choose("plane", plane, PLANES) == "stress":
        return 9.0 * E * horizon * s0**2 / (4.0 * math.pi)
    return 12.0 * E * horizon * s0**2 / (5.0 * math.pi)
