"""The Robotarium's centralized single-integrator barrier certificates (benchmark baselines).

Re-implementations, from their published formulations, of the two versions of
the team-wide safety filter in ``rps/utilities/barrier_certificates.py`` of the
Robotarium Python simulator (github.com/robotarium/robotarium_python_simulator),
so that ``scripts/bench.py`` can time our filters against both on the same team
configurations:

* **legacy** ``create_single_integrator_barrier_certificate``
  (:class:`RobotariumBarrier`);
* **V2** ``create_si_barrier_certificate`` (:class:`RobotariumSIBarrier`), the
  function of upstream's current release (commit ``aeaacdd``), which replaced
  the legacy one.

Nothing in the running system imports this module; it needs ``cvxopt`` (a
benchmark-only dependency, the solver both versions use), imported when a
certificate is created.

Both solve one QP over all inputs ``u = (u_1, ..., u_N)`` (2N variables),

    min  ||u - u_hat||^2
    s.t. -2 (x_i - x_j)^T (u_i - u_j) <= gamma h_ij^3     for every pair i < j,
         h_ij = ||x_i - x_j||^2 - D_s^2,

a zeroing CBF with the cubic class-K function ``alpha(h) = gamma h^3``, every
one of the ``N (N - 1) / 2`` pairs enforced (no sensing range), with CVXOPT's
dense interior-point ``qp`` (``P = 2 I`` sparse, ``G`` dense) run with
``reltol = feastol = 1e-2``, ``maxiters = 50`` and CVXOPT's default
``abstol = 1e-7`` (upstream sets them globally in ``cvxopt.solvers.options``;
here they are passed to each call).  Neither has an
arena-boundary row (upstream's ``..._with_boundary`` variants do).

**Legacy.**  Speed limit before the QP: the *nominal* inputs whose norm exceeds
``magnitude_limit`` are scaled onto the circle ``|u_hat_i| = magnitude_limit``;
the QP itself has no speed rows, so its output may exceed the limit (upstream
leaves that to the robots' actuator saturation).  The QP's ``x`` is returned
whatever CVXOPT's status.

**V2.**  ``u_hat`` is the nominal, unscaled; the speed limit is inside the QP,
an octagon of 8 rows per robot after the pair rows,

    c_k^T u_i <= b_k,   c_k = (cos(k pi / 4), sin(k pi / 4)),   k = 0, ..., 7,
    b_0 = r,   b_k = r cos(pi / 8) for k >= 1,   r = magnitude_limit,

in upstream's row order (robot by robot, k ascending).  With ``r cos(pi / 8)``
on all eight faces the octagon is inscribed in the circle ``|u| = r`` (its
vertices on it); upstream's ``create_si_barrier_certificate`` puts the ``+x``
face at ``r`` instead (its ``..._with_boundary`` variant does not), which moves
the two vertices beside it out to ``|u| = r sqrt(1 + (sqrt(2) cos(pi / 8) -
1)^2) = 1.046 r``: re-implemented as published.  The QP's ``x`` is returned
only when CVXOPT reports ``'optimal'``; otherwise (``'unknown'``: iteration
limit or numerical trouble, or the solver raising, e.g. a singular KKT system)
every robot gets **zero** velocity (upstream warns "QP failed. Commanding zero
velocities.").  With N < 2 the nominal is returned unchanged (no QP, no speed
limit).

Upstream takes ``(2, N)`` arrays, one robot per column, and reshapes them in
Fortran order to ``(u_1x, u_1y, u_2x, ...)``; here robots are rows of ``(N, 2)``
arrays and the same vector is their C-order reshape, so the QP is the same.
By default the constraint matrix is built with numpy, which can only make these
baselines faster than upstream; ``python_loop=True`` builds it with upstream's
Python loops (pair by pair, then robot by robot) instead.
"""
from dataclasses import dataclass
import math
from typing import Optional

import numpy as np

__all__ = ['RobotariumParams', 'RobotariumResult', 'RobotariumBarrier',
           'RobotariumSIBarrier', 'octagon_rows', 'dense_rows_bytes']


@dataclass(frozen=True)
class RobotariumParams:
    """Parameters of the Robotarium barrier certificates (both versions; upstream's defaults).

    Attributes
    ----------
    barrier_gain : float
        Gain ``gamma`` of ``alpha(h) = gamma h^3`` [1/(s m^4)] (Robotarium: 100).
    safety_radius : float
        Centre-to-centre safety distance ``D_s`` [m] (0.15).
    magnitude_limit : float
        Speed limit ``r`` [m/s] (0.2): legacy scales the nominal to it before
        the QP, V2 bounds the output by the octagon.
    reltol, feastol : float
        CVXOPT relative-gap and feasibility tolerances (Robotarium: 1e-2).
    maxiters : int
        CVXOPT interior-point iteration limit (Robotarium: 50).
    abstol : float
        CVXOPT absolute-gap tolerance (Robotarium: not set, CVXOPT's 1e-7).
    """

    barrier_gain: float = 100.0
    safety_radius: float = 0.15
    magnitude_limit: float = 0.2
    reltol: float = 1e-2
    feastol: float = 1e-2
    maxiters: int = 50
    abstol: float = 1e-7

    def __post_init__(self):
        """Validate the parameters."""
        for name in ('barrier_gain', 'safety_radius', 'magnitude_limit', 'reltol', 'feastol',
                     'abstol'):
            if not getattr(self, name) > 0.0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        if int(self.maxiters) != self.maxiters or self.maxiters < 1:
            raise ValueError(f'maxiters must be an integer >= 1, got {self.maxiters!r}')


@dataclass
class RobotariumResult:
    """Outcome of one certificate call.

    Attributes
    ----------
    U : numpy.ndarray, shape (N, 2)
        Filtered inputs [m/s], as the certificate returns them (legacy: the
        QP's ``x``; V2: ``x`` if optimal, else zeros).
    U_hat : numpy.ndarray, shape (N, 2)
        The QP's target [m/s]: the nominal after the magnitude limit (legacy),
        the nominal itself (V2).
    status : str
        CVXOPT's status, ``'optimal'`` or ``'unknown'``, or ``'error: ...'``
        when the solver raised (V2 only; legacy lets it raise).
    G : numpy.ndarray, shape (M, 2N)
        Constraint matrix of ``G u <= h``.
    h : numpy.ndarray, shape (M,)
        Its right-hand side.
    x_qp : numpy.ndarray or None, shape (N, 2)
        The QP's ``x`` whatever the status (``None`` if the solver raised).
    """

    U: np.ndarray
    U_hat: np.ndarray
    status: str
    G: np.ndarray
    h: np.ndarray
    x_qp: Optional[np.ndarray] = None

    def max_violation(self) -> float:
        """Largest ``(G U - h)_k`` over the rows, 0 if every row holds."""
        if self.h.size == 0:
            return 0.0
        return float(max(0.0, (self.G @ self.U.reshape(-1) - self.h).max()))


def octagon_rows(magnitude_limit: float):
    """V2's speed octagon of one robot: ``c_k^T u_i <= b_k``, k = 0..7, upstream's order.

    Parameters
    ----------
    magnitude_limit : float
        ``r`` [m/s].

    Returns
    -------
    C : numpy.ndarray, shape (8, 2)
        ``(cos(k pi / 4), sin(k pi / 4))``, written as upstream writes them
        (0, +-1 and +-1/sqrt(2)).
    b : numpy.ndarray, shape (8,)
        ``r`` for k = 0 (the +x face), ``r cos(pi / 8)`` for the others [m/s].
    """
    s = 1.0 / math.sqrt(2.0)
    C = np.array(((1.0, 0.0), (s, s), (0.0, 1.0), (-s, s),
                  (-1.0, 0.0), (-s, -s), (0.0, -1.0), (s, -s)))
    b = np.full(8, magnitude_limit * math.cos(math.pi / 8.0))
    b[0] = magnitude_limit
    return C, b


def dense_rows_bytes(n_robots: int, octagon: bool) -> int:
    """Bytes of the dense float64 ``G`` of one call (CVXOPT holds a second copy)."""
    rows = n_robots * (n_robots - 1) // 2 + (8 * n_robots if octagon else 0)
    return 8 * rows * 2 * n_robots


class _PairBarrier:
    """The pair rows and the CVXOPT call both versions share."""

    octagon = False

    def __init__(self, n_robots: int, params: Optional[RobotariumParams] = None,
                 python_loop: bool = False):
        import cvxopt  # benchmark-only dependency

        if n_robots < 1:
            raise ValueError('n_robots must be >= 1')
        self.params = params if params is not None else RobotariumParams()
        self.n_robots = N = int(n_robots)
        self._cvxopt = cvxopt
        self.python_loop = bool(python_loop)
        self._pi, self._pj = np.triu_indices(N, k=1)
        # P = 2 I as a CVXOPT sparse matrix, as upstream; rebuilt per call there.
        self._P = cvxopt.spmatrix(2.0, range(2 * N), range(2 * N))
        p = self.params
        self._options = dict(show_progress=False, reltol=p.reltol, feastol=p.feastol,
                             abstol=p.abstol, maxiters=int(p.maxiters))

    def constraints(self, X) -> tuple:
        """Constraint rows ``G u <= h`` for positions ``X``.

        Parameters
        ----------
        X : array_like, shape (N, 2)
            Robot positions [m].

        Returns
        -------
        G : numpy.ndarray, shape (M, 2N)
            First the pair rows, pairs i < j in order: ``-2 e`` at robot i's
            columns and ``+2 e`` at robot j's, ``e = x_i - x_j``; then, for V2,
            the 8 octagon rows of each robot (:func:`octagon_rows`).
        h : numpy.ndarray, shape (M,)
            ``gamma (||e||^2 - D_s^2)^3`` for the pairs, ``b_k`` for the octagon.
        """
        p = self.params
        N = self.n_robots
        X = np.asarray(X, dtype=float).reshape(N, 2)
        if self.python_loop:
            return self._constraints_loop(X)
        pi, pj = self._pi, self._pj
        n_pairs = pi.size
        e = X[pi] - X[pj]
        h_pair = (e * e).sum(axis=1) - p.safety_radius ** 2
        n_rows = n_pairs + (8 * N if self.octagon else 0)
        G = np.zeros((n_rows, 2 * N))
        h = np.empty(n_rows)
        rows = np.arange(n_pairs)
        G[rows, 2 * pi] = -2.0 * e[:, 0]
        G[rows, 2 * pi + 1] = -2.0 * e[:, 1]
        G[rows, 2 * pj] = 2.0 * e[:, 0]
        G[rows, 2 * pj + 1] = 2.0 * e[:, 1]
        h[:n_pairs] = p.barrier_gain * h_pair ** 3
        if self.octagon:
            C, b = octagon_rows(p.magnitude_limit)
            robot = np.repeat(np.arange(N), 8)
            rows = n_pairs + np.arange(8 * N)
            G[rows, 2 * robot] = np.tile(C[:, 0], N)
            G[rows, 2 * robot + 1] = np.tile(C[:, 1], N)
            h[n_pairs:] = np.tile(b, N)
        return G, h

    def _constraints_loop(self, X: np.ndarray) -> tuple:
        """The same rows as :meth:`constraints`, built one by one as upstream does."""
        p = self.params
        N = self.n_robots
        n_pairs = N * (N - 1) // 2
        n_rows = n_pairs + (8 * N if self.octagon else 0)
        G = np.zeros((n_rows, 2 * N))
        h = np.zeros(n_rows)
        count = 0
        for i in range(N - 1):
            for j in range(i + 1, N):
                error = X[i] - X[j]
                h_ij = error[0] * error[0] + error[1] * error[1] - p.safety_radius ** 2
                G[count, (2 * i, 2 * i + 1)] = -2.0 * error
                G[count, (2 * j, 2 * j + 1)] = 2.0 * error
                h[count] = p.barrier_gain * h_ij ** 3
                count += 1
        if self.octagon:
            C, b = octagon_rows(p.magnitude_limit)
            for i in range(N):
                for k in range(8):
                    G[count, 2 * i:2 * i + 2] = C[k]
                    h[count] = b[k]
                    count += 1
        return G, h

    def _qp(self, U_hat: np.ndarray, G: np.ndarray, h: np.ndarray):
        """CVXOPT's ``qp(P, -2 u_hat, G, h)``: its status and ``x`` as (N, 2)."""
        cvx = self._cvxopt
        q = cvx.matrix(-2.0 * U_hat.reshape(-1))
        out = cvx.solvers.qp(self._P, q, cvx.matrix(G), cvx.matrix(h), options=self._options)
        return str(out['status']), np.array(out['x'], dtype=float).reshape(self.n_robots, 2)


class RobotariumBarrier(_PairBarrier):
    """Legacy ``create_single_integrator_barrier_certificate`` for ``n_robots`` robots.

    Parameters
    ----------
    n_robots : int
        Number of robots N (>= 1).
    params : RobotariumParams, optional
        Certificate parameters.
    python_loop : bool, optional
        Build the constraint rows pair by pair in Python, as upstream does
        (same rows, slower); default: vectorised with numpy.
    """

    def solve(self, X, U_nom) -> RobotariumResult:
        """Filter the nominal inputs of the whole team.

        Parameters
        ----------
        X : array_like, shape (N, 2)
            Robot positions [m].
        U_nom : array_like, shape (N, 2)
            Nominal single-integrator velocities [m/s].

        Returns
        -------
        RobotariumResult
            Filtered inputs (the QP's ``x`` whatever the status), the limited
            nominal and the constraint rows.
        """
        N = self.n_robots
        lim = self.params.magnitude_limit
        U_hat = np.array(U_nom, dtype=float).reshape(N, 2)
        norms = np.hypot(U_hat[:, 0], U_hat[:, 1])
        over = norms > lim
        U_hat[over] *= (lim / norms[over])[:, None]
        G, h = self.constraints(X)
        if N == 1:  # no pair: the QP is unconstrained
            return RobotariumResult(U_hat.copy(), U_hat, 'optimal', G, h, U_hat.copy())
        status, x = self._qp(U_hat, G, h)
        return RobotariumResult(x, U_hat, status, G, h, x)


class RobotariumSIBarrier(_PairBarrier):
    """V2 ``create_si_barrier_certificate`` (upstream's current release) for ``n_robots`` robots.

    The speed octagon is inside the QP and the output is zero unless CVXOPT
    reports ``'optimal'`` (see the module docstring).

    Parameters
    ----------
    n_robots : int
        Number of robots N (>= 1).
    params : RobotariumParams, optional
        Certificate parameters (``magnitude_limit`` is the octagon's ``r``).
    python_loop : bool, optional
        Build the rows one by one in Python, as upstream does (same rows,
        slower); default: vectorised with numpy.
    """

    octagon = True

    def solve(self, X, U_nom) -> RobotariumResult:
        """Filter the nominal inputs of the whole team.

        Parameters
        ----------
        X : array_like, shape (N, 2)
            Robot positions [m].
        U_nom : array_like, shape (N, 2)
            Nominal single-integrator velocities [m/s].

        Returns
        -------
        RobotariumResult
            Filtered inputs (the QP's ``x`` if optimal, else zeros), the
            nominal and the constraint rows.
        """
        N = self.n_robots
        U_hat = np.array(U_nom, dtype=float).reshape(N, 2)
        if N < 2:  # upstream returns its input unchanged: no QP, no speed limit
            G, h = np.zeros((0, 2 * N)), np.zeros(0)
            return RobotariumResult(U_hat.copy(), U_hat, 'optimal', G, h, U_hat.copy())
        G, h = self.constraints(X)
        try:
            status, x = self._qp(U_hat, G, h)
        except (ArithmeticError, ValueError) as exc:    # e.g. a singular KKT system
            return RobotariumResult(np.zeros((N, 2)), U_hat, f'error: {exc}', G, h, None)
        U = x if status == 'optimal' else np.zeros((N, 2))
        return RobotariumResult(U, U_hat, status, G, h, x)
