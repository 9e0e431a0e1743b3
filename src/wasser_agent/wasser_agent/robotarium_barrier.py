"""Robotarium's centralized single-integrator barrier certificate (benchmark baseline only).

A re-implementation, from its published formulation, of
``rps.utilities.barrier_certificates.create_single_integrator_barrier_certificate``
of the Robotarium Python simulator, so that ``scripts/bench.py`` can time our
filters against it on the same team configurations.  Nothing in the running
system imports this module; it needs ``cvxopt`` (a benchmark-only dependency),
imported when a certificate is created.

The Robotarium solves, over all inputs ``u = (u_1, ..., u_N)`` (2N variables),

    min  ||u - u_hat||^2
    s.t. -2 (x_i - x_j)^T (u_i - u_j) <= gamma h_ij^3     for every pair i < j,
         h_ij = ||x_i - x_j||^2 - D_s^2,

a zeroing CBF with the cubic class-K function ``alpha(h) = gamma h^3``, every
one of the ``N (N - 1) / 2`` pairs enforced (no sensing range), with CVXOPT's
dense interior-point ``qp`` run with ``reltol = feastol = 1e-2``,
``maxiters = 50``.

Speed limit, as the Robotarium does it: the *nominal* inputs whose norm exceeds
``magnitude_limit`` are scaled down onto the circle ``|u_hat_i| = magnitude_limit``
before the QP; the QP itself has no speed rows, so its output may exceed the
limit (the Robotarium leaves that to the robots' actuator saturation).  There is
no arena-boundary constraint either.  The options are passed to this ``qp``
call instead of being set globally in ``cvxopt.solvers.options``.  By default
the constraint matrix is built with numpy, which can only make this baseline
faster than upstream; ``python_loop=True`` builds it with upstream's Python
double loop over the pairs instead.
"""
from dataclasses import dataclass
from typing import Optional

import numpy as np

__all__ = ['RobotariumParams', 'RobotariumResult', 'RobotariumBarrier']


@dataclass(frozen=True)
class RobotariumParams:
    """Parameters of the Robotarium barrier certificate.

    Attributes
    ----------
    barrier_gain : float
        Gain ``gamma`` of ``alpha(h) = gamma h^3`` [1/(s m^4)] (Robotarium: 100).
    safety_radius : float
        Centre-to-centre safety distance ``D_s`` [m].
    magnitude_limit : float
        Nominal inputs are scaled down to this speed before the QP [m/s].
    reltol, feastol : float
        CVXOPT relative-gap and feasibility tolerances (Robotarium: 1e-2).
    maxiters : int
        CVXOPT interior-point iteration limit (Robotarium: 50).
    """

    barrier_gain: float = 100.0
    safety_radius: float = 0.15
    magnitude_limit: float = 0.2
    reltol: float = 1e-2
    feastol: float = 1e-2
    maxiters: int = 50

    def __post_init__(self):
        """Validate the parameters."""
        for name in ('barrier_gain', 'safety_radius', 'magnitude_limit', 'reltol', 'feastol'):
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
        Filtered inputs [m/s] (the QP's ``x``, as the Robotarium returns it).
    U_hat : numpy.ndarray, shape (N, 2)
        Nominal inputs after the magnitude limit [m/s].
    status : str
        CVXOPT's status: ``'optimal'`` or ``'unknown'`` (iteration limit or
        numerical trouble; the Robotarium uses ``x`` regardless).
    G : numpy.ndarray, shape (N (N - 1) / 2, 2N)
        Constraint matrix of ``G u <= h``.
    h : numpy.ndarray, shape (N (N - 1) / 2,)
        Right-hand side ``gamma h_ij^3``.
    """

    U: np.ndarray
    U_hat: np.ndarray
    status: str
    G: np.ndarray
    h: np.ndarray

    def max_violation(self) -> float:
        """Largest ``(G u - h)_k`` over the rows, 0 if every row holds [m^2/s]."""
        if self.h.size == 0:
            return 0.0
        return float(max(0.0, (self.G @ self.U.reshape(-1) - self.h).max()))


class RobotariumBarrier:
    """The Robotarium's centralized barrier certificate for ``n_robots`` robots.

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
        # H = 2 I as a CVXOPT sparse matrix, as upstream; rebuilt per call there.
        self._H = cvxopt.spmatrix(2.0, range(2 * N), range(2 * N))
        self._options = dict(show_progress=False, reltol=self.params.reltol,
                             feastol=self.params.feastol, maxiters=int(self.params.maxiters))

    def constraints(self, X) -> tuple:
        """Constraint rows ``G u <= h`` for positions ``X``.

        Parameters
        ----------
        X : array_like, shape (N, 2)
            Robot positions [m].

        Returns
        -------
        G : numpy.ndarray, shape (N (N - 1) / 2, 2N)
            Row of pair (i, j): ``-2 e`` at robot i's columns and ``+2 e`` at
            robot j's, ``e = x_i - x_j``.
        h : numpy.ndarray, shape (N (N - 1) / 2,)
            ``gamma (||e||^2 - D_s^2)^3``.
        """
        p = self.params
        N = self.n_robots
        X = np.asarray(X, dtype=float).reshape(N, 2)
        if self.python_loop:
            return self._constraints_loop(X)
        pi, pj = self._pi, self._pj
        e = X[pi] - X[pj]
        h_pair = (e * e).sum(axis=1) - p.safety_radius ** 2
        G = np.zeros((pi.size, 2 * N))
        rows = np.arange(pi.size)
        G[rows, 2 * pi] = -2.0 * e[:, 0]
        G[rows, 2 * pi + 1] = -2.0 * e[:, 1]
        G[rows, 2 * pj] = 2.0 * e[:, 0]
        G[rows, 2 * pj + 1] = 2.0 * e[:, 1]
        return G, p.barrier_gain * h_pair ** 3

    def _constraints_loop(self, X: np.ndarray) -> tuple:
        """The same rows as :meth:`constraints`, built pair by pair as upstream does."""
        p = self.params
        N = self.n_robots
        G = np.zeros((N * (N - 1) // 2, 2 * N))
        h = np.zeros(N * (N - 1) // 2)
        count = 0
        for i in range(N - 1):
            for j in range(i + 1, N):
                error = X[i] - X[j]
                h_ij = error[0] * error[0] + error[1] * error[1] - p.safety_radius ** 2
                G[count, (2 * i, 2 * i + 1)] = -2.0 * error
                G[count, (2 * j, 2 * j + 1)] = 2.0 * error
                h[count] = p.barrier_gain * h_ij ** 3
                count += 1
        return G, h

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
            Filtered inputs, the limited nominal and the constraint rows.
        """
        cvx = self._cvxopt
        N = self.n_robots
        lim = self.params.magnitude_limit
        U_hat = np.array(U_nom, dtype=float).reshape(N, 2)
        norms = np.hypot(U_hat[:, 0], U_hat[:, 1])
        over = norms > lim
        U_hat[over] *= (lim / norms[over])[:, None]
        G, h = self.constraints(X)
        q = cvx.matrix(-2.0 * U_hat.reshape(-1))
        if N == 1:  # no pair: the QP is unconstrained
            return RobotariumResult(U_hat.copy(), U_hat, 'optimal', G, h)
        out = cvx.solvers.qp(self._H, q, cvx.matrix(G), cvx.matrix(h), options=self._options)
        U = np.array(out['x'], dtype=float).reshape(N, 2)
        return RobotariumResult(U, U_hat, str(out['status']), G, h)
