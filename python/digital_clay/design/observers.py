"""Observer design (thesis ch. 5): the proportional-integral observer and the inverse-plant
disturbance observer.

**Conditioning.** The pin model mixes m/s with Pa and time constants from 1 µs to 5 ms: the
observability matrix of the augmented pair has a condition number near 1e16, and Ackermann's
formula on raw SI states gives garbage (or refuses). The design therefore works on a scaled
system: a diagonal similarity ``x = S z`` that balances the rows and columns of the augmented
matrix (``scipy.linalg.matrix_balance``), and a time scale ``s = ω0·s'`` with ``ω0`` the
geometric mean of the desired pole magnitudes. Ackermann's formula (``control.acker``) runs on
``(S⁻¹ A S / ω0, C S)`` with poles ``p/ω0``; the gains are mapped back by ``L = ω0·S·L'`` and
checked by recomputing the closed-loop eigenvalues in SI.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
import numpy.typing as npt
import scipy.linalg as sla
import scipy.signal as sig

from .models import ParameterSet, linearize


class ObserverDesignError(ValueError):
    """A condition of the observer design failed; the message names it."""


def _rank(M: npt.ArrayLike, scale: bool = True) -> int:
    """Numerical rank after equilibrating rows and columns (so that units do not decide it):
    rows and columns are scaled alternately towards unit norm, which leaves the rank as it is."""
    M = np.asarray(M, dtype=float)
    if scale:
        for _ in range(50):
            r = np.linalg.norm(M, axis=1)
            M = M / np.sqrt(np.where(r > 0, r, 1))[:, None]
            c = np.linalg.norm(M, axis=0)
            M = M / np.sqrt(np.where(c > 0, c, 1))[None, :]
    s = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(s > 1e-10 * s[0])) if s.size and s[0] > 0 else 0


def _scaled(A: npt.NDArray[np.float64], C: npt.NDArray[np.float64], poles: npt.ArrayLike,
            time_scale: bool) -> tuple[npt.NDArray[np.float64], float]:
    """Balancing similarity S and time scale ω0 for ``(A, C)`` and the desired poles."""
    _, S = sla.matrix_balance(A, permute=False, separate=False)
    mags = np.abs(np.asarray(poles, dtype=complex))
    w0 = float(np.exp(np.mean(np.log(mags[mags > 0])))) if time_scale and np.any(mags > 0) else 1.0
    return S, w0


def place_observer(A: npt.ArrayLike, C: npt.ArrayLike, poles: npt.ArrayLike, time_scale: bool = True
                   ) -> tuple[npt.NDArray[np.float64], dict[str, float | npt.NDArray[np.float64]]]:
    """Gain ``L`` with ``eig(A − L C) = poles`` for a single-output pair, by Ackermann's formula
    on the scaled system (module docstring; ``time_scale=False`` for discrete systems). Raises :class:`ObserverDesignError` if the scaled
    pair is not observable or the placed poles are off by more than 1e-6 (relative)."""
    A, C = np.asarray(A, float), np.atleast_2d(np.asarray(C, float))
    S, w0 = _scaled(A, C, poles, time_scale)
    Az, Cz = np.linalg.solve(S, A @ S) / w0, C @ S
    obs = control.obsv(Az, Cz)
    if _rank(obs, scale=False) < A.shape[0]:
        raise ObserverDesignError("the scaled pair (A, C) is not observable: pole placement is impossible")
    Lz = np.asarray(control.acker(Az.T, Cz.T, np.asarray(poles) / w0)).reshape(-1, 1)
    L = w0 * (S @ Lz)
    placed = np.sort_complex(np.linalg.eigvals(A - L @ C))
    wanted = np.sort_complex(np.asarray(poles, dtype=complex))
    scale = np.maximum(np.abs(wanted), 1e-12 if time_scale else 1.0)
    if np.max(np.abs(placed - wanted) / scale) > 1e-6:
        raise ObserverDesignError(f"pole placement missed: got {placed}, wanted {wanted}")
    info: dict[str, float | npt.NDArray[np.float64]] = {
        "balancing_diagonal": np.diag(S), "time_scale_rad_s": w0,
        "observability_condition_raw": float(np.linalg.cond(control.obsv(A, C))),
        "observability_condition_scaled": float(np.linalg.cond(obs))}
    return L, info


@dataclass
class PioDesign:
    """A proportional-integral observer (eq. 5.5, 5.23) in continuous and discrete time."""

    #: Continuous gains: state correction L1 (n×1), disturbance integral L2 (1×1), L3 = p·N.
    L1: np.ndarray
    L2: np.ndarray
    L3: np.ndarray
    #: Discretisation at ``dt`` (eq. 5.22): Φ = e^{AT}, Γ = ∫e^{Aτ}B dτ, F = ∫e^{Aτ}N dτ.
    Phi: np.ndarray
    Gamma: np.ndarray
    F: np.ndarray
    #: Discrete gains (eq. 5.23): the thesis' scaling L1·T²/2, L2·T, and L3,D = F.
    L1d: np.ndarray
    L2d: np.ndarray
    L3d: np.ndarray
    #: Spectral radius of the discrete error dynamics with those gains (< 1: stable).
    discrete_spectral_radius: float
    #: Discrete gains placed on the discrete model itself (``place_discrete``): the slowest
    #: poles mapped by z = e^{pT} on the part of (Φ_aug, C_aug) that one sample can observe;
    #: the pressure modes that decay within a sample are left at their own (≈0) eigenvalues.
    L1z: np.ndarray
    L2z: np.ndarray
    discrete_spectral_radius_placed: float
    observable_dimension: int
    dt: float
    poles: np.ndarray
    conditioning: dict[str, float | npt.NDArray[np.float64]]


def _split(sys: control.StateSpace) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64],
                                            npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """A, B (control input), N (disturbance input), C of a model from :func:`linearize`."""
    A, B, C = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C))
    if B.shape[1] != 2 or C.shape[0] != 1:
        raise ObserverDesignError("the model needs two inputs (control, disturbance) and one output, as linearize() gives")
    return A, B[:, :1], B[:, 1:], C


def pio(sys: control.StateSpace, poles: npt.ArrayLike, dt: float = 1e-3, p: float = 1.0) -> PioDesign:
    """Design the PIO of eq. 5.5 for ``sys`` (from :func:`~digital_clay.design.models.linearize`)
    with the error-dynamics poles ``poles`` (n + 1 of them), then discretise with a zero-order
    hold at ``dt`` (eq. 5.22–5.23).

    Checks, each raising :class:`ObserverDesignError` naming it: (A, C) observable (Theorem 1);
    ``rank [[A, N], [C, 0]] = n + 1`` (eq. 5.9/5.17); the augmented pair
    ``([[A, N], [0, 0]], [C, 0])`` observable (eq. 5.11); and the same rank for (Φ, F, C).
    """
    A, B, N, C = _split(sys)
    n = A.shape[0]
    poles = np.asarray(poles, dtype=complex)
    if poles.size != n + 1:
        raise ObserverDesignError(f"a PIO for {n} states needs {n + 1} poles, got {poles.size}")
    if np.any(poles.real >= 0):
        raise ObserverDesignError(f"observer poles must be in the left half-plane, got {poles}")
    if _rank(control.obsv(A / np.max(np.abs(np.linalg.eigvals(A))), C)) < n:
        raise ObserverDesignError("(A, C) is not observable (Theorem 1)")
    if _rank(np.block([[A, N], [C, np.zeros((1, 1))]])) < n + 1:
        raise ObserverDesignError("rank [[A, N], [C, 0]] < n + r (eq. 5.9): the unknown input cannot be estimated")
    L3 = p * N
    Aa = np.block([[A, L3], [np.zeros((1, n + 1))]])
    Ca = np.hstack([C, np.zeros((1, 1))])
    try:
        L, info = place_observer(Aa, Ca, poles.real if np.all(poles.imag == 0) else poles)
    except ObserverDesignError as e:
        raise ObserverDesignError(f"the augmented pair ([[A, N], [0, 0]], [C, 0]) (eq. 5.11): {e}") from None
    L1, L2 = L[:n], L[n:]
    # Zero-order hold of [A B N] in one matrix exponential.
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n:n + 1], M[:n, n + 1:] = A, B, N
    E = sla.expm(M * dt)
    Phi, Gamma, F = E[:n, :n], E[:n, n:n + 1], E[:n, n + 1:]
    if _rank(np.block([[Phi, F], [C, np.zeros((1, 1))]])) < n + 1:
        raise ObserverDesignError("rank [[Φ, F], [C, 0]] < n + r (Chang's assumption 2)")
    L1d, L2d, L3d = L1 * dt**2 / 2, L2 * dt, F
    Ad = np.block([[Phi - L1d @ C, L3d], [-L2d @ C, np.eye(1)]])
    Pa = np.block([[Phi, F], [np.zeros((1, n)), np.eye(1)]])
    Lz, dim = place_discrete(Pa, Ca, np.exp(poles * dt))
    Az = Pa - Lz @ Ca
    return PioDesign(L1=L1, L2=L2, L3=L3, Phi=Phi, Gamma=Gamma, F=F, L1d=L1d, L2d=L2d, L3d=L3d,
                     discrete_spectral_radius=float(np.max(np.abs(np.linalg.eigvals(Ad)))),
                     L1z=Lz[:n], L2z=Lz[n:], discrete_spectral_radius_placed=float(np.max(np.abs(np.linalg.eigvals(Az)))),
                     observable_dimension=dim, dt=dt, poles=poles, conditioning=info)


def place_discrete(Phi: npt.NDArray[np.float64], C: npt.NDArray[np.float64],
                   z_poles: npt.ArrayLike) -> tuple[npt.NDArray[np.float64], int]:
    """Observer gain for a discrete single-output pair whose fast modes vanish within a sample.

    The unobservable subspace ``U`` (numerically: the directions the equilibrated observability
    matrix maps below 1e-9 of its largest singular value) is invariant under Φ; in an orthonormal
    basis ``[V_o, V_u]`` with ``V_u`` spanning ``U`` the pair is ``[[A11, 0], [A21, A22]]``,
    ``[C1, 0]``. The gain ``L = V_o L1`` places the slowest ``dim(V_o)`` of ``z_poles`` on
    ``(A11, C1)``; the error in ``U`` decays with ``A22`` (the pressure modes, eigenvalues ≈ 0)."""
    # Work in coordinates where every state is seen with unit weight by the observability
    # matrix; there the singular vectors separate observable from unobservable directions.
    O = control.obsv(Phi, C)
    d = np.linalg.norm(O, axis=0)
    d = np.where(d > 0, d, 1.0)
    Phi_s, C_s = (Phi * d[:, None]) / d[None, :], C / d[None, :]
    _, sv, vt = np.linalg.svd(control.obsv(Phi_s, C_s))
    dim = int(np.sum(sv > 1e-9 * sv[0]))
    if dim == 0:
        raise ObserverDesignError("nothing of the discrete model is observable")
    V_o = vt[:dim].T  # orthonormal, orthogonal to the (invariant) unobservable directions
    A11 = V_o.T @ Phi_s @ V_o
    C1 = C_s @ V_o
    z = np.asarray(z_poles)
    slow = z[np.argsort(-np.abs(z))][:dim]
    L1, _ = place_observer(A11, C1, slow, time_scale=False)
    return (V_o @ L1) / d[:, None], dim


@dataclass
class DobDesign:
    """An inverse-plant disturbance observer (eq. 5.28–5.36), discrete transfer functions as
    ``(numerator, denominator)`` coefficient arrays in powers of z⁻¹."""

    #: Plant x_v → displacement, continuous (eq. 5.28).
    plant: control.TransferFunction
    #: Q filter, continuous (eq. 5.29) and discrete (eq. 5.30).
    q_continuous: control.TransferFunction
    q_discrete: tuple[np.ndarray, np.ndarray]
    #: z^{−delay}·Q·P⁻¹ (eq. 5.31), discrete: displacement → equivalent spool input, delayed by
    #: ``delay`` samples so that it is causal; the input branch uses z^{−delay}·Q to match.
    q_inverse_plant: tuple[np.ndarray, np.ndarray]
    delay: int
    #: Zeros of the sampled plant outside the unit circle, reflected inside for a stable inverse.
    reflected_zeros: np.ndarray
    #: Valve model u → x_v, discrete (eq. 5.36).
    valve: tuple[np.ndarray, np.ndarray]
    #: Force (N) per unit of spool-equivalent disturbance at low frequency.
    force_per_input: float
    cutoff_hz: float
    dt: float


def _stable_numerator(num: npt.NDArray[np.float64]) -> tuple[np.ndarray, np.ndarray]:
    """The plant numerator with its zeros outside the unit circle reflected inside (z → 1/z̄),
    scaled to keep its DC value: its inverse is then stable. A zero-order hold puts a sampling
    zero beyond −1 on plants of relative degree ≥ 3; inverting it exactly would diverge."""
    roots = np.roots(num)
    outside = np.abs(roots) >= 1.0
    if not outside.any():
        return np.asarray(num, float), np.array([])
    fixed = np.where(outside, 1.0 / np.conj(roots), roots)
    new = np.real(np.poly(fixed)) * num[0]
    new *= np.polyval(num, 1.0) / np.polyval(new, 1.0)
    return new, roots[outside]


def dob(params: ParameterSet, cutoff_hz: float = 30.0, dt: float = 1e-3, order: int = 4,
        valve_input_scale: float = 100.0) -> DobDesign:
    """Design the disturbance observer of thesis 5.4 for a parameter set.

    The plant is x_v → y (displacement: the velocity model of eq. 4.33 with an integrator,
    as eq. 5.28). Q is an ``order``-th order Butterworth low-pass at ``cutoff_hz``
    (``scipy.signal.butter``; at 30 Hz and 1 kHz its coefficients are eq. 5.30's). Q·P⁻¹ is Q
    times the inverse of the plant discretised with a zero-order hold; the valve is the ZOH of
    ``K/(τs + 1)`` with input ``u`` scaled by ``valve_input_scale`` (the thesis' duty in %
    gives eq. 5.36: 0.002175 z⁻¹ / (1 − 0.8187 z⁻¹)). Sampling zeros outside the unit circle
    are reflected inside before inverting (``reflected_zeros`` lists them).
    """
    if not 0 < cutoff_hz < 0.5 / dt:
        raise ValueError(f"cutoff_hz = {cutoff_hz} must be in (0, {0.5 / dt}) for dt = {dt}")
    sys = linearize(params, order=3)
    velocity = control.ss2tf(sys[0, 0])
    plant = control.minreal(velocity * control.tf([1], [1, 0]), verbose=False)
    b, a = sig.butter(order, 2 * np.pi * cutoff_hz, analog=True)
    q_continuous = control.tf(b, a)
    qb, qa = sig.butter(order, cutoff_hz, fs=1.0 / dt)
    pd = control.sample_system(plant, dt, method="zoh")
    pn = np.trim_zeros(np.atleast_1d(np.squeeze(pd.num[0][0])), "f")
    pden = np.atleast_1d(np.squeeze(pd.den[0][0]))
    delay = len(pden) - len(pn)
    pn, reflected = _stable_numerator(pn)
    # In powers of z⁻¹: P = z^{-d}·pn/pden with d = deg(pden) − deg(pn) (a delay); Q·P⁻¹ keeps
    # the delay on Q's side, (qb·pden)/(qa·pn), which is what a causal filter can run.
    num, den = np.polymul(qb, pden), np.polymul(qa, pn)
    lead = den[np.flatnonzero(np.abs(den) > 0)[0]]
    num, den = num / lead, np.trim_zeros(den / lead, "f")
    tau, gain = params.valve_time_constant_s, params.valve_gain * valve_input_scale
    pole = np.exp(-dt / tau)
    valve = (np.array([0.0, gain * (1 - pole)]), np.array([1.0, -pole]))
    # A force F_d and the spool act on the velocity through their own channels; at low
    # frequency one unit of spool input moves the pin like this many newtons.
    force_per_input = float(np.real(control.dcgain(sys[0, 0]) / control.dcgain(sys[0, 1])))
    return DobDesign(plant=plant, q_continuous=q_continuous, q_discrete=(qb, qa), q_inverse_plant=(num, den),
                     delay=delay, reflected_zeros=reflected, valve=valve, force_per_input=force_per_input, cutoff_hz=cutoff_hz, dt=dt)
