"""Actuator identification: pure delay + first-order lag from valve command to load-cell force.

Model (uniform sample step dt): y[k] = a y[k-1] + (1 - a) u[k - d],  F[k] = K y[k] + c,
with a = exp(-dt / tau). For each (tau, d) the gain K (N) and offset c (N) are a linear least-squares
fit, so the search is over two scalars only: a coarse grid on block-averaged data, then a fine search
at the full rate. The delay uncertainty is the spread of the delay over a bootstrap of gait cycles.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from calibration.signals import first_order_lowpass


@dataclass(frozen=True)
class ActuatorSegment:
    """Command ``u`` (0..1) and force ``f`` (N) on one uniform grid of step ``dt`` (s) starting at ``t0``;
    ``cycle_bounds`` are sample-index pairs [start, end) of gait cycles (for the bootstrap)."""

    u: np.ndarray
    f: np.ndarray
    dt: float
    t0: float = 0.0
    cycle_bounds: np.ndarray = field(default_factory=lambda: np.empty((0, 2), dtype=np.int64))


@dataclass(frozen=True)
class ActuatorFit:
    """Identified actuator (s, N); ``r2`` of the force explained; ``xcorr_delay_s`` is the peak of the
    command-force cross-correlation (delay + lag, for comparison)."""

    delay_s: float
    time_constant_s: float
    gain_n: float
    offset_n: float
    r2: float
    delay_uncertainty_s: float
    xcorr_delay_s: float
    n_cycles: int
    sse_delays_s: np.ndarray      # fine-stage delay grid (s) ...
    sse_curve: np.ndarray         # ... and the SSE over it at the best time constant


@dataclass(frozen=True)
class _Stats:
    sse: np.ndarray
    gain: np.ndarray
    offset: np.ndarray
    sst: float


_XCORR_WINDOW_S = 120.0   # the cross-correlation delay (report only) uses the first 2 min of data
_TAIL = 1e-12  # impulse-response truncation of the first-order lag (relative weight left out)


@dataclass(frozen=True)
class _Prepared:
    """One segment ready for fast lag scans: ``corr[L] = sum_k f[k] u[k - L]`` over the fit window
    k in [max_lag, n), with u[j < 0] = u[0] (the lag starts in steady state)."""

    u: np.ndarray
    sf: float
    sff: float
    n: int
    corr: np.ndarray


def _prepare(u: np.ndarray, f: np.ndarray, max_lag: int, max_memory: int) -> _Prepared:
    nn = u.size
    fw = np.zeros(nn)
    fw[max_lag:] = f[max_lag:]
    pad = max_lag + max_memory
    u_ext = np.concatenate((np.full(pad, u[0]), u))
    size = 1 << int(np.ceil(np.log2(u_ext.size + nn)))
    # c[m] = sum_j fw[j] u_ext[j + m'] ... computed as the correlation of fw with u_ext, then re-indexed
    spec = np.fft.rfft(fw, size) * np.conj(np.fft.rfft(u_ext, size))
    c = np.fft.irfft(spec, size)
    # sum_k fw[k] u_ext[k + pad - L] = c[-(pad - L)] (circular index)
    lags = np.arange(pad)
    corr = c[(lags - pad) % size]
    fv = f[max_lag:]
    return _Prepared(u, float(fv.sum()), float(fv @ fv), int(fv.size), corr)


def _lag_stats(prepared: list[_Prepared], alpha: float, lags: np.ndarray, max_lag: int) -> _Stats:
    """SSE, gain and offset of the LS fit F ~ K y[k - d] + c for each lag d (samples), all segments."""
    nl = lags.size
    n = 0.0
    sf = sff = 0.0
    sy = np.zeros(nl)
    syy = np.zeros(nl)
    sfy = np.zeros(nl)
    for p in prepared:
        u = p.u
        nn = u.size
        y = first_order_lowpass(u, alpha, y0=float(u[0]))
        n += p.n
        sf += p.sf
        sff += p.sff
        # window sums of y[k - d] and y[k - d]^2 over k in [max_lag, nn) from cumulative sums
        c1 = np.concatenate(([0.0], np.cumsum(y)))
        c2 = np.concatenate(([0.0], np.cumsum(y * y)))
        lo = max_lag - lags
        hi = nn - lags
        sy += c1[hi] - c1[lo]
        syy += c2[hi] - c2[lo]
        # sum_k f[k] y[k - d] = sum_m h[m] corr[d + m], h the lag's impulse response
        m = min(p.corr.size - int(lags.max()), int(np.ceil(np.log(_TAIL) / np.log(alpha))) + 1 if alpha > 0 else 1)
        h = (1.0 - alpha) * alpha ** np.arange(m)
        win = np.lib.stride_tricks.sliding_window_view(p.corr, m)
        sfy += win[lags] @ h
    var_y = syy - sy * sy / n
    cov = sfy - sf * sy / n
    sst = sff - sf * sf / n
    with np.errstate(divide="ignore", invalid="ignore"):
        gain = np.where(var_y > 0, cov / var_y, 0.0)
    sse = sst - gain * cov
    offset = (sf - gain * sy) / n
    return _Stats(sse, gain, offset, sst)


def _block_mean(x: np.ndarray, q: int) -> np.ndarray:
    n = (x.size // q) * q
    return x[:n].reshape(-1, q).mean(axis=1)


def _parabola_min(y: np.ndarray, i: int) -> float:
    """Sub-sample position of the minimum of y near index i (parabola through 3 points)."""
    if i <= 0 or i >= y.size - 1:
        return float(i)
    den = y[i - 1] - 2 * y[i] + y[i + 1]
    return float(i) + (0.5 * (y[i - 1] - y[i + 1]) / den if den > 0 else 0.0)


def xcorr_delay(u: np.ndarray, f: np.ndarray, dt: float, max_delay_s: float) -> float:
    """Lag (s, >= 0) of the peak cross-correlation of force after command (mean removed)."""
    du = u - u.mean()
    df = f - f.mean()
    nfft = 1 << int(np.ceil(np.log2(u.size * 2)))
    c = np.fft.irfft(np.fft.rfft(df, nfft) * np.conj(np.fft.rfft(du, nfft)), nfft)
    m = int(max_delay_s / dt)
    return float(np.argmax(c[: m + 1]) * dt)


def fit_actuator(segments: list[ActuatorSegment], max_delay_s: float = 0.3,
                 tau_range_s: tuple[float, float] = (0.003, 0.5), n_bootstrap: int = 200,
                 seed: int = 0) -> ActuatorFit:
    """Identify delay and time constant (see module doc). All segments must share ``dt``.

    Raises ValueError when the command never changes (delay not identifiable).
    """
    if not segments:
        raise ValueError("no actuator data")
    dt = segments[0].dt
    if any(abs(s.dt - dt) > 1e-9 * dt for s in segments):
        raise ValueError("all actuator segments must share one sample step")
    if max(float(np.ptp(s.u)) for s in segments) < 0.02:
        raise ValueError("the command never changes; record a trial with assistance on to fit the actuator")
    # coarse: block means at ~5 ms, tau on a log grid, all lags
    q = max(1, int(round(0.005 / dt)))
    dtc = dt * q
    max_lag_c = int(np.ceil(max_delay_s / dtc))
    mem_c = int(np.ceil(-np.log(_TAIL) * tau_range_s[1] / dtc)) + 1
    coarse = [_prepare(_block_mean(s.u, q), _block_mean(s.f, q), max_lag_c, mem_c) for s in segments]
    lags_c = np.arange(max_lag_c + 1)
    taus = np.geomspace(tau_range_s[0], tau_range_s[1], 28)
    best = (np.inf, 0, 0)
    for i, tau in enumerate(taus):
        st = _lag_stats(coarse, float(np.exp(-dtc / tau)), lags_c, max_lag_c)
        j = int(np.argmin(st.sse))
        if st.sse[j] < best[0]:
            best = (float(st.sse[j]), i, j)
    _, i_tau, j_lag = best
    # block averaging delays the signals by (q - 1) / 2 samples equally: the lag itself is unbiased
    d_center = int(round(j_lag * q))
    half = int(np.ceil(2 * q + 0.01 / dt))
    lags = np.arange(max(0, d_center - half), d_center + half + 1)
    max_lag = int(lags.max())
    full = [_prepare(s.u, s.f, max_lag, int(np.ceil(-np.log(_TAIL) * tau_range_s[1] / dt)) + 1) for s in segments]

    def evaluate(tau: float) -> tuple[float, _Stats]:
        st = _lag_stats(full, float(np.exp(-dt / tau)), lags, max_lag)
        return float(st.sse.min()), st

    # fine: golden-section search on log(tau) between the neighbours of the coarse optimum
    lo = np.log(taus[max(i_tau - 1, 0)])
    hi = np.log(taus[min(i_tau + 1, taus.size - 1)])
    g = (np.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - g * (hi - lo), lo + g * (hi - lo)
    f1, f2 = evaluate(np.exp(x1))[0], evaluate(np.exp(x2))[0]
    for _ in range(12):
        if f1 < f2:
            hi, x2, f2 = x2, x1, f1
            x1 = hi - g * (hi - lo)
            f1 = evaluate(np.exp(x1))[0]
        else:
            lo, x1, f1 = x1, x2, f2
            x2 = lo + g * (hi - lo)
            f2 = evaluate(np.exp(x2))[0]
    tau = float(np.exp(0.5 * (lo + hi)))
    _, st = evaluate(tau)
    j = int(np.argmin(st.sse))
    d_samples = lags[0] + _parabola_min(st.sse, j)
    r2 = 1.0 - float(st.sse[j]) / st.sst if st.sst > 0 else 0.0
    unc, n_cycles = _bootstrap_delay(segments, float(np.exp(-dt / tau)), lags, st, n_bootstrap, seed)
    n_xc = min(segments[0].u.size, int(round(_XCORR_WINDOW_S / dt)))   # a comparison figure: 2 min suffice
    xc = xcorr_delay(segments[0].u[:n_xc], segments[0].f[:n_xc], dt, max_delay_s)
    return ActuatorFit(
        delay_s=float(d_samples * dt), time_constant_s=tau, gain_n=float(st.gain[j]),
        offset_n=float(st.offset[j]), r2=r2,
        delay_uncertainty_s=float(np.hypot(unc, dt / np.sqrt(12.0))), xcorr_delay_s=xc,
        n_cycles=n_cycles, sse_delays_s=lags * dt, sse_curve=st.sse,
    )


def _bootstrap_delay(segments: list[ActuatorSegment], alpha: float, lags: np.ndarray, st: _Stats,
                     n_bootstrap: int, seed: int) -> tuple[float, int]:
    """Std (s) of the delay over cycle-bootstrap resamples of the per-cycle SSE curves."""
    dt = segments[0].dt
    per_cycle = []
    for s in segments:
        if s.cycle_bounds.size == 0:
            continue
        y = first_order_lowpass(s.u, alpha, y0=float(s.u[0]))
        bounds = s.cycle_bounds[s.cycle_bounds[:, 0] >= lags.max()]
        if bounds.size == 0:
            continue
        lo = int(bounds[:, 0].min())
        hi = int(bounds[:, 1].max())
        rows = np.empty((bounds.shape[0], lags.size))
        starts = bounds[:, 0] - lo
        for j, d in enumerate(lags):
            r = s.f[lo:hi] - (st.gain[j] * y[lo - d: hi - d] + st.offset[j])
            c = np.concatenate(([0.0], np.cumsum(r * r)))
            rows[:, j] = c[bounds[:, 1] - lo] - c[starts]
        per_cycle.append(rows)
    if not per_cycle:
        return float("nan"), 0
    sse_c = np.vstack(per_cycle)
    nc = sse_c.shape[0]
    if nc < 3:
        return float("nan"), nc
    rng = np.random.default_rng(seed)
    w = rng.multinomial(nc, np.full(nc, 1.0 / nc), size=n_bootstrap).astype(float)
    curves = w @ sse_c
    est = np.array([lags[0] + _parabola_min(c, int(np.argmin(c))) for c in curves])
    return float(np.std(est) * dt), nc
