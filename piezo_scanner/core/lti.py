"""Fast simulation of a discrete LTI system over a whole input array ("lifting" by blocks).

For blocks of L samples, ``x[b+1] = A^L x[b] + W u_b`` and ``y_b = O x[b] + T u_b`` with
precomputed ``O = [C; CA; ...; CA^(L-1)]``, the block Toeplitz ``T`` of Markov parameters and
``W = [A^(L-1)B ... AB B]``. The inner work is matrix products (BLAS); only the block-start
states are found in a Python loop, N/L steps. Results equal sample-by-sample stepping to round-off.
"""

from __future__ import annotations

import numpy as np

from piezo_scanner.core.plant import StateSpace


class BlockSimulator:
    def __init__(self, sys: StateSpace, block: int = 64):
        A, B, C, D = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
        n, m = B.shape
        p = C.shape[0]
        L = int(block)
        powers = [np.eye(n)]
        for _ in range(L):
            powers.append(A @ powers[-1])
        self.AL = powers[L]
        self.O = np.vstack([C @ powers[j] for j in range(L)])  # (L p, n)
        markov = [D] + [C @ powers[j - 1] @ B for j in range(1, L)]  # h[0] = D, h[j] = C A^(j-1) B
        T = np.zeros((L * p, L * m))
        for i in range(L):
            for j in range(i + 1):
                T[i * p : (i + 1) * p, j * m : (j + 1) * m] = markov[i - j]
        self.T = T
        self.W = np.hstack([powers[L - 1 - j] @ B for j in range(L)])  # (n, L m)
        self.A, self.B = A, B
        self.n, self.m, self.p, self.L = n, m, p, L
        self._rows: dict = {}  # output -> its rows of O and T, transposed (run_blocks)

    def run(self, u: np.ndarray, x0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Outputs y (N, p) for inputs u (N, m) from state x0; and the state after the last
        sample."""
        u = np.asarray(u, float).reshape(len(u), self.m)
        N, L = u.shape[0], self.L
        nb = -(-N // L)
        U, X = self._blocks(u, x0)
        Y = X[:nb] @ self.O.T + U @ self.T.T  # (nb, L p)
        Y = Y.reshape(nb * L, self.p)[:N]
        # the state after sample N-1 (inside the last block when N is not a multiple of L)
        start = (nb - 1) * L
        x_end = X[nb - 1].copy()
        for j in range(N - start):
            x_end = self.A @ x_end + self.B @ u[start + j]
        return Y, x_end

    def _blocks(self, u: np.ndarray, x0: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The inputs by block U (nb, L m), zero after the last sample, and the block-start states
        X (nb + 1, n) from x0."""
        N, L = u.shape[0], self.L
        nb = -(-N // L)
        U = np.zeros((nb * L, self.m))
        U[:N] = u
        U = U.reshape(nb, L * self.m)
        # (nb, n): the input part of each block's state update, by products of Z_ROWS blocks (the
        # last one overlapping the one before), or one product for a shorter run, so that a row's
        # value does not depend on the run's length (BLAS may sum a small product in another order
        # than a large one): a run continued by chunks of whole Z_ROWS blocks gets one run's states
        step = self.Z_ROWS
        if nb <= step:
            Z = U @ self.W.T
        else:
            Z = np.empty((nb, self.n))
            for b0 in range(0, nb, step):
                a = min(b0, nb - step)
                Z[a : a + step] = U[a : a + step] @ self.W.T
        X = np.empty((nb + 1, self.n))
        X[0] = np.zeros(self.n) if x0 is None else x0
        AL = self.AL
        for b in range(nb):
            X[b + 1] = AL @ X[b] + Z[b]
        return U, X

    def run_blocks(
        self, u: np.ndarray, x0: np.ndarray, column: int
    ) -> tuple[np.ndarray, np.ndarray]:
        """Output ``column`` (N) for inputs u (N, m) from state x0, by the block products of
        :meth:`outputs` restricted to that output's rows; and the state at the start of the next
        block (after the last block, zero-padded when N is not a multiple of the block)."""
        u = np.asarray(u, float).reshape(len(u), self.m)
        N, L = u.shape[0], self.L
        nb = -(-N // L)
        U, X = self._blocks(u, x0)
        rows = self._rows.get(column)
        if rows is None:
            rows = self._rows[column] = (
                np.ascontiguousarray(self.O[column :: self.p].T),
                np.ascontiguousarray(self.T[column :: self.p].T),
            )
        Y = X[:nb] @ rows[0] + U @ rows[1]  # (nb, L)
        return Y.reshape(nb * L)[:N], X[nb]

    # blocks whose state updates :meth:`_blocks` computes at a time (64 samples a block: 65,536
    # samples)
    Z_ROWS = 1024

    # blocks whose outputs :meth:`outputs` computes at a time (64 samples a block: 16,384 samples)
    CHUNK_BLOCKS = 256

    def outputs(self, u: np.ndarray, columns=None, x0: np.ndarray | None = None) -> np.ndarray:
        """The outputs ``columns`` (default: all) of :meth:`run`, (N, len(columns)), for inputs u
        (N, m) from state x0: the same values, computed CHUNK_BLOCKS blocks at a time, so that only
        the columns asked for are held for the whole run. Every chunk is a product of
        CHUNK_BLOCKS rows (the last one overlaps the one before), or, for a shorter run, the one
        product :meth:`run` computes."""
        return self.outputs_and_state(u, columns, x0)[0]

    def outputs_and_state(
        self, u: np.ndarray, columns=None, x0: np.ndarray | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`outputs`, and the state at the start of the block after the last (after the last
        sample when N is a whole number of blocks): a run continued from it by chunks of whole
        CHUNK_BLOCKS gives the outputs of one run, bit for bit."""
        u = np.asarray(u, float).reshape(len(u), self.m)
        N, L, p = u.shape[0], self.L, self.p
        columns = list(range(p)) if columns is None else list(columns)
        nb = -(-N // L)
        U, X = self._blocks(u, x0)
        out = np.empty((nb * L, len(columns)))
        step = self.CHUNK_BLOCKS
        for b0 in range(0, nb, step):
            a = max(0, min(b0, nb - step))  # (the last chunk: as many rows as the others)
            b1 = min(nb, a + step)
            Y = X[a:b1] @ self.O.T + U[a:b1] @ self.T.T  # (b1 - a, L p)
            out[a * L : b1 * L] = Y.reshape((b1 - a) * L, p)[:, columns]
        return out[:N], X[nb]


def simulate(
    sys: StateSpace, u: np.ndarray, x0: np.ndarray | None = None, block: int = 64
) -> np.ndarray:
    """y (N, p) of the discrete system ``sys`` for inputs u (N, m)."""
    return BlockSimulator(sys, block).run(u, x0)[0]
