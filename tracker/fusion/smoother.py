"""Rauch-Tung-Striebel backward pass over the error-state filter's stored steps (replay, offline).

Why: a causal filter knows at step k only the measurements up to k; between magnetic updates its
position is dead reckoning that the next update corrects only from then on. The backward pass spreads
every correction over the steps that led to it (paper's discussion; magnetic.md section 5).

Error-state form. Each StepRecord k holds the transition A_k = A_(k-1 -> k), the prior P^-_k (after
the predict to k, about the prior nominal), the posterior P_k (after the updates at k and the reset,
about the posterior nominal) and the injected correction c_k (None: no update). After the reset the
filtered error about the posterior nominal is zero, so the textbook recursion
    G_k   = P_k A_(k+1)^T (P^-_(k+1))^-1
    x^s_k = x_k|k + G_k (x^s_(k+1) - x_(k+1)|k),     P^s_k = P_k + G_k (P^s_(k+1) - P^-_(k+1)) G_k^T
needs x^s_(k+1) about the *prior* nominal of k+1 (where A and P^- live). The filter's reset says
dx_post = Gr (dx_prior - c), Gr = I + 1/2 [c_theta x] on the orientation block (filter.reset_jacobian),
so with T = Gr^-1:
    dx_k^s = G_k (T dx_(k+1)^s + c_(k+1)),     P_k^s = P_k + G_k (T P_(k+1)^s T^T - P^-_(k+1)) G_k^T.
Only the 15 core states take part: the magnetic error states (15:) are white from step to step (A rows
zero), so they carry nothing backwards. The smoothed error is injected into the stored posterior
nominal exactly as the filter injects: p + dp, v + dv, Exp(dtheta) R, b_a + db_a, b_w + db_w.

Bounded memory: :class:`ChunkedSmoother` keeps at most ``window + lag`` records; each full buffer is
smoothed backwards from its end, its first ``window`` steps are emitted and dropped, the last ``lag``
stay as the next buffer's start. A step is emitted with at least ``lag`` steps of future behind it, and
the truncation's error decays with the lag. The bias states carry information over seconds (tau_a =
10 s), so the lag must be seconds too: on the run of tests/test_fusion_smoother.py (default
FilterOptions, fixes every 0.6 s, window 240) the worst position difference to the whole-recording
pass is 3.0 / 1.2 / 0.52 / 0.26 mm at a lag of 0.6 / 1.8 / 3.6 / 6 s, against a smoothed sigma of
3.4 mm: use about 6 s (720 steps) for replay. Cost per step: one 15x15 solve and four 15x15 products
(about 45 us in CPython), times (window + lag) / window for the overlap; memory about (window + lag)
x 5 kB (the 15 core states' records; 5 MB at 240 + 720). ``flush()`` smooths the tail exactly (the true end).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from tracker.fusion.filter import (
    BA_IDX,
    BW_IDX,
    N_CORE,
    P_IDX,
    POSE_INDICES,
    TH_IDX,
    V_IDX,
    NominalState,
    StepRecord,
    reset_jacobian,
)


@dataclass(frozen=True, slots=True)
class SmoothedStep:
    """The smoothed estimate at one filter step."""

    step: int
    nominal: NominalState  # the stored posterior nominal with the smoothed error injected
    covariance: np.ndarray  # (15, 15) smoothed core error covariance, about ``nominal``
    error: np.ndarray  # (15,) the smoothed error that was injected (about the filtered posterior)

    @property
    def pose_covariance(self) -> np.ndarray:
        """(6, 6) over (position m, orientation rad as a global rotation vector): the Pose's."""
        return self.covariance[np.ix_(POSE_INDICES, POSE_INDICES)]


def _core(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=float)[:N_CORE, :N_CORE]


def inject(nominal: NominalState, dx: np.ndarray) -> NominalState:
    """nominal (+) dx, the filter's injection of a 15-state error."""
    return NominalState(
        nominal.position_m + dx[P_IDX],
        nominal.velocity_mps + dx[V_IDX],
        Rotation.from_rotvec(dx[TH_IDX]).as_matrix() @ nominal.R_global_sensor,
        nominal.acc_bias_mps2 + dx[BA_IDX],
        nominal.gyr_bias_radps + dx[BW_IDX],
    )


def _check(records: Sequence[StepRecord]) -> None:
    for i in range(1, len(records)):
        prev, rec = records[i - 1], records[i]
        if rec.step != prev.step + rec.span:
            raise ValueError(
                f"smoother: records must be consecutive steps; step {rec.step} (a transition over "
                f"{rec.span}) follows {prev.step} (record {i})"
            )
        if rec.transition is None:
            raise ValueError(
                f"smoother: record {i} (step {rec.step}) has no transition from step {prev.step}"
            )


def _reset_inverse(correction: np.ndarray | None) -> np.ndarray | None:
    """T = Gr^-1 (identity but the orientation block) of the reset at a step; None when identity."""
    if correction is None:
        return None
    dth = np.asarray(correction, dtype=float)[TH_IDX]
    if not dth.any():
        return None
    T = np.eye(N_CORE)
    T[TH_IDX, TH_IDX] = np.linalg.inv(reset_jacobian(dth))
    return T


def rts_smooth(records: Sequence[StepRecord]) -> list[SmoothedStep]:
    """Smooth a run of consecutive steps (oldest first) backwards from its last; one SmoothedStep each.

    Raises ValueError when the steps are not consecutive or a transition is missing after the first.
    """
    records = list(records)
    if not records:
        return []
    _check(records)
    n = len(records)
    out: list[SmoothedStep | None] = [None] * n
    dx = np.zeros(N_CORE)
    P_s = _core(records[-1].P_post).copy()
    out[-1] = SmoothedStep(records[-1].step, records[-1].post, P_s, dx.copy())
    for k in range(n - 2, -1, -1):
        nxt = records[k + 1]
        A = _core(nxt.transition)
        P_prior = _core(nxt.P_prior)
        P_k = _core(records[k].P_post)
        # G = P_k A^T (P^-)^-1 = ((P^-)^-1 A P_k)^T, both covariances symmetric.
        G = np.linalg.solve(P_prior, A @ P_k).T
        T = _reset_inverse(nxt.correction)
        dx_prior = dx if T is None else T @ dx  # x^s_(k+1) about the prior nominal of k+1
        P_next = P_s if T is None else T @ P_s @ T.T
        if nxt.correction is not None:
            dx_prior = dx_prior + np.asarray(nxt.correction, dtype=float)[:N_CORE]
        dx = G @ dx_prior
        P_s = P_k + G @ (P_next - P_prior) @ G.T
        P_s = 0.5 * (P_s + P_s.T)
        out[k] = SmoothedStep(records[k].step, inject(records[k].post, dx), P_s, dx.copy())
    return out  # type: ignore[return-value]


class ChunkedSmoother:
    """RTS in bounded memory: push records as the filter makes them, get smoothed steps back in order.

    window: steps emitted per backward pass; lag: steps of future each emitted step has at least (the
    overlap carried to the next pass). Latency of an emitted step: between lag and window + lag steps.
    """

    def __init__(self, window_steps: int, lag_steps: int) -> None:
        if not (isinstance(window_steps, int) and window_steps >= 1):
            raise ValueError(
                f"ChunkedSmoother: window_steps must be a positive integer, got {window_steps!r}"
            )
        if not (isinstance(lag_steps, int) and lag_steps >= 0):
            raise ValueError(f"ChunkedSmoother: lag_steps must be a non-negative integer, got {lag_steps!r}")
        self.window_steps, self.lag_steps = window_steps, lag_steps
        self._buffer: list[StepRecord] = []
        self.passes = 0

    def push(self, record: StepRecord) -> list[SmoothedStep]:
        """Add the next step's record; returns the steps that became final (possibly none)."""
        if self._buffer:
            _check([self._buffer[-1], record])
        self._buffer.append(record)
        if len(self._buffer) < self.window_steps + self.lag_steps:
            return []
        smoothed = rts_smooth(self._buffer)
        self.passes += 1
        self._buffer = self._buffer[self.window_steps :]
        return smoothed[: self.window_steps]

    def flush(self) -> list[SmoothedStep]:
        """Smooth and emit what is buffered (the recording's end: exact, no future is missing)."""
        smoothed = rts_smooth(self._buffer)
        if self._buffer:
            self.passes += 1
        self._buffer = []
        return smoothed

    def __len__(self) -> int:
        return len(self._buffer)


def smooth_chunked(
    records: Iterable[StepRecord], window_steps: int, lag_steps: int
) -> Iterator[SmoothedStep]:
    """All records through a ChunkedSmoother: the smoothed steps in order, in bounded memory."""
    smoother = ChunkedSmoother(window_steps, lag_steps)
    for rec in records:
        yield from smoother.push(rec)
    yield from smoother.flush()
