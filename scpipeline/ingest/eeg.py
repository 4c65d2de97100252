"""EEG band power at Fz and Cz per study stage (the paper's Sec. "HV driver EEG": Baseline,
Interaction, After; theta, alpha, beta). The ``/eeg`` messages are described in
data_schema/README.md ("EEG"); the bands are ``vocabulary.EEG_BANDS``.

Recipe:

1. ``preprocess``: 0.5-45 Hz Butterworth band-pass (order 4, zero-phase ``sosfiltfilt``, so
   the effective magnitude response is the square of an order-4 filter) plus an
   ``iirnotch`` (Q = 30, about 1.7 Hz wide at 50 Hz) at the mains frequency. The whole
   record is filtered once, before the stages are cut, so the stage edges carry no filter
   transients.
2. ``band_power``: Welch's method (periodic Hann window, ``nperseg = window_s * fs``, 50 %
   overlap, constant detrend per segment, one-sided density in uV^2/Hz). The segment loop is
   done here rather than inside ``scipy.signal.welch`` so that segments can be rejected
   before averaging: a segment whose peak-to-peak amplitude on a channel exceeds
   ``artefact_uv`` (a blink or other EOG artefact, typically 100-300 uV at Fz) or that
   holds a non-finite sample is dropped *for that channel only*. Each segment's spectrum is
   ``scipy.signal.periodogram`` with the same window, so with nothing rejected the result
   equals ``scipy.signal.welch`` on the same data (tested).
3. Band power is the trapezoid integral (``np.trapezoid``) of the averaged PSD over the
   frequency bins in the half-open band ``[lo, hi)``, so a bin on a shared edge (8 Hz,
   13 Hz) belongs to exactly one band. Trapezoid, not Simpson: Simpson's 4/2 weights
   under-count a narrow peak on an even bin by ~11 %.

   Known bias of this rule: the trapezoid over the bins ``lo .. hi - df`` spans
   ``hi - lo - df``, so a *flat* spectrum is under-counted by ``df / (hi - lo)`` (at the
   default 0.5 Hz resolution: theta 12.5 %, alpha 10 %, beta 3 %). A narrow peak inside
   the band is exact. The bias is the same in every stage, so it cancels in
   ``GR = (P_base - P_int) / P_base``; compare absolute powers only with the same rule.

Powers are in uV^2 when the input is in microvolts. A result is invalid (power NaN, with a
reason) when the signal is shorter than one window, when every segment of a channel was
rejected, or when a band does not fit below Nyquist at the frequency resolution.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from scpipeline.contract import vocabulary

BANDPASS_HZ: tuple[float, float] = (0.5, 45.0)
"""Pass band of the pre-filter, Hz."""

BANDPASS_ORDER = 4
"""Butterworth order of the pre-filter (doubled in effect by the forward-backward pass)."""

NOTCH_Q = 30.0
"""Quality factor of the mains notch: -3 dB width = line_hz / Q (1.7 Hz at 50 Hz)."""

WINDOW = "hann_periodic"
"""Welch window; the scipy 1.17 name of the default (periodic) Hann window."""

FloatArray = NDArray[np.float64]


def _as_2d(x: np.ndarray, name: str = "x") -> FloatArray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"{name} must have shape (n_channels, n_samples), got {arr.shape}")
    return arr


def _check_fs(fs: float) -> None:
    if not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"fs must be a positive sampling rate in Hz, got {fs}")


@functools.lru_cache(maxsize=16)
def _prefilter_sos(fs: float, line_hz: float | None) -> FloatArray:
    """Second-order sections of band-pass (or high-pass) and optional notch (read-only:
    designed once per rate, every record of a study shares them)."""
    # scipy.signal is imported on first use (about 1 s): a process that imports this module
    # but filters no EEG (a replay, a report, an ingest of logs without EEG) never pays it.
    from scipy import signal

    nyq = fs / 2.0
    lo, hi = BANDPASS_HZ
    if lo >= nyq:
        raise ValueError(f"fs = {fs} Hz is too low for a {lo} Hz high-pass")
    if hi < nyq:
        sos = signal.butter(BANDPASS_ORDER, [lo, hi], btype="bandpass", fs=fs, output="sos")
    else:
        # The upper edge is at or above Nyquist: nothing to cut there, high-pass only.
        sos = signal.butter(BANDPASS_ORDER, lo, btype="highpass", fs=fs, output="sos")
    if line_hz is not None and 0.0 < line_hz < nyq:
        b, a = signal.iirnotch(line_hz, NOTCH_Q, fs=fs)
        sos = np.vstack([sos, signal.tf2sos(b, a)])
    out = np.array(sos, dtype=np.float64)
    out.flags.writeable = False
    return out


def preprocess(x: np.ndarray, fs: float, line_hz: float | None = 50.0) -> FloatArray:
    """Band-pass 0.5-45 Hz and notch the mains frequency, zero phase.

    Args:
        x: EEG, shape ``(n_channels, n_samples)``, microvolts. Must be finite.
        fs: sampling rate, Hz.
        line_hz: mains frequency (50 or 60 Hz). ``None``, or a value at or above Nyquist
            (``fs / 2``), skips the notch. If 45 Hz is at or above Nyquist the band-pass
            becomes a 0.5 Hz high-pass.

    Returns:
        Filtered EEG, same shape, microvolts. Signals shorter than scipy's default pad
        length are filtered with a shorter pad (``n - 1`` samples) instead of failing; their
        edges then carry filter transients (``band_power`` marks anything shorter than one
        window invalid anyway). An empty signal is returned as an empty copy.
    """
    from scipy import signal  # on first use, as in _prefilter_sos

    _check_fs(fs)
    arr = _as_2d(x)
    if not np.all(np.isfinite(arr)):
        raise ValueError("x contains NaN or inf; interpolate or split the record first")
    n = arr.shape[1]
    if n < 2:
        return arr.copy()
    sos = _prefilter_sos(fs, line_hz).copy()  # sosfiltfilt takes writable sections only
    # scipy's default padlen for sosfiltfilt; it must be smaller than the signal.
    n_zeros = min(int((sos[:, 2] == 0).sum()), int((sos[:, 5] == 0).sum()))
    default_padlen = 3 * (2 * len(sos) + 1 - n_zeros)
    padlen = min(default_padlen, n - 1)
    return np.asarray(signal.sosfiltfilt(sos, arr, axis=-1, padlen=padlen), dtype=np.float64)


@dataclass(frozen=True)
class BandPowerResult:
    """Band power per channel and band, with the segment bookkeeping.

    Shapes: ``power`` and ``valid`` ``(n_channels, n_bands)`` (uV^2; NaN where invalid);
    ``n_segments`` / ``n_rejected`` ``(n_channels,)`` (segments averaged / dropped as
    artefacts); ``reason[c][b]`` is ``""`` where valid, else why not; ``freqs``
    ``(n_freqs,)`` Hz and ``psd`` ``(n_channels, n_freqs)`` uV^2/Hz, the averaged spectrum
    (NaN for a channel with no clean segment; empty when the signal is shorter than one
    window).
    """

    bands: tuple[str, ...]
    edges: tuple[tuple[float, float], ...]
    power: FloatArray
    valid: NDArray[np.bool_]
    n_segments: NDArray[np.int64]
    n_rejected: NDArray[np.int64]
    reason: tuple[tuple[str, ...], ...]
    freqs: FloatArray
    psd: FloatArray
    fs: float
    nperseg: int
    noverlap: int

    def band(self, name: str) -> FloatArray:
        """Power of one band for every channel, shape ``(n_channels,)``, uV^2."""
        return self.power[:, self.bands.index(name)]


def _check_bands(bands: Mapping[str, tuple[float, float]]) -> None:
    if not bands:
        raise ValueError("bands must not be empty")
    for name, (lo, hi) in bands.items():
        if not (0.0 <= lo < hi):
            raise ValueError(f"band {name!r} must satisfy 0 <= lo < hi, got ({lo}, {hi})")


def band_power(
    x: np.ndarray,
    fs: float,
    bands: Mapping[str, tuple[float, float]] = vocabulary.EEG_BANDS,
    *,
    window_s: float = 2.0,
    overlap: float = 0.5,
    artefact_uv: float = 100.0,
) -> BandPowerResult:
    """Welch band power with per-channel, per-segment artefact rejection.

    Args:
        x: EEG, shape ``(n_channels, n_samples)``, microvolts, normally ``preprocess``-ed.
        fs: sampling rate, Hz.
        bands: name -> ``(lo, hi)`` Hz, half-open.
        window_s: Welch segment length, s (2 s gives 0.5 Hz resolution, two cycles at 1 Hz).
        overlap: fraction of a segment shared with the next, in ``[0, 1)``.
        artefact_uv: a segment whose peak-to-peak amplitude on a channel is above this
            (uV) is dropped for that channel; ``np.inf`` disables rejection.

    Returns:
        A ``BandPowerResult``; see the module docstring for the integration rule.
    """
    return _band_powers([_as_2d(x)], fs, bands, window_s, overlap, artefact_uv)[0]


def _band_powers(
    cuts: Sequence[FloatArray],
    fs: float,
    bands: Mapping[str, tuple[float, float]],
    window_s: float,
    overlap: float,
    artefact_uv: float,
) -> list[BandPowerResult]:
    """:func:`band_power` of each of ``cuts`` (n_channels, n_i), all at ``fs``: the Welch
    segments of every cut of one channel count are transformed together (each segment's
    spectrum is its own: the results are those of one cut at a time)."""
    _check_fs(fs)
    _check_bands(bands)
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"overlap must be in [0, 1), got {overlap}")
    nperseg = round(window_s * fs)
    if nperseg < 2:
        raise ValueError(f"window_s * fs must give at least 2 samples, got {nperseg}")
    noverlap = round(overlap * nperseg)
    names = tuple(bands)
    edges = tuple((float(lo), float(hi)) for lo, hi in bands.values())
    common: dict[str, Any] = {"bands": names, "edges": edges, "fs": float(fs)}
    common.update(nperseg=nperseg, noverlap=noverlap)
    out: list[BandPowerResult | None] = [None] * len(cuts)
    groups: dict[int, list[int]] = {}
    for i, arr in enumerate(cuts):
        if arr.shape[1] < nperseg:
            why = (
                f"signal shorter than one window: {arr.shape[1]} samples < nperseg {nperseg} "
                f"({window_s} s at {fs} Hz)"
            )
            out[i] = _invalid(arr.shape[0], names, why, common)
        else:
            groups.setdefault(arr.shape[0], []).append(i)
    for idx in groups.values():
        spectra = _clean_psds([cuts[i] for i in idx], fs, nperseg, nperseg - noverlap, artefact_uv)
        for i, (freqs, psd, n_used, n_seg_total) in zip(idx, spectra, strict=True):
            masks, band_reason = _band_bins(freqs, names, edges, fs, nperseg)
            rejected_all = (
                f"no clean segment: all {n_seg_total} rejected "
                f"(peak-to-peak > {artefact_uv} uV or non-finite)"
            )
            power, valid, reasons = _integrate(freqs, psd, n_used, masks, band_reason, rejected_all)
            out[i] = BandPowerResult(
                power=power,
                valid=valid,
                n_segments=n_used,
                n_rejected=(n_seg_total - n_used).astype(np.int64),
                reason=reasons,
                freqs=np.asarray(freqs, dtype=np.float64),
                psd=np.asarray(psd, dtype=np.float64),
                **common,
            )
    return [r for r in out if r is not None]


def _invalid(
    n_ch: int, names: tuple[str, ...], why: str, common: dict[str, Any]
) -> BandPowerResult:
    """The result of a signal shorter than one window: every band invalid for ``why``."""
    return BandPowerResult(
        power=np.full((n_ch, len(names)), np.nan),
        valid=np.zeros((n_ch, len(names)), dtype=bool),
        n_segments=np.zeros(n_ch, dtype=np.int64),
        n_rejected=np.zeros(n_ch, dtype=np.int64),
        reason=tuple(tuple(why for _ in names) for _ in range(n_ch)),
        freqs=np.zeros(0),
        psd=np.zeros((n_ch, 0)),
        **common,
    )


def _clean_psds(
    cuts: Sequence[FloatArray], fs: float, nperseg: int, step: int, artefact_uv: float
) -> list[tuple[FloatArray, FloatArray, NDArray[np.int64], int]]:
    """Per cut (n_channels, n_i; one channel count, each at least one segment long): the
    frequencies (n_freqs,), the PSD averaged over each channel's clean segments
    (n_channels, n_freqs; NaN for a channel with none), the clean segments per channel and
    the segments in all. The segments of all cuts go through one periodogram."""
    from scipy import signal  # on first use, as in _prefilter_sos

    # Same segment starts as scipy.signal.welch: 0, step, 2 step, ... while a full one fits.
    parts = [np.lib.stride_tricks.sliding_window_view(a, nperseg, axis=-1)[:, ::step] for a in cuts]
    segs = parts[0] if len(parts) == 1 else np.concatenate(parts, axis=1)
    finite = np.all(np.isfinite(segs), axis=-1)  # (n_ch, n_seg)
    clean_segs = np.where(finite[..., None], segs, 0.0)
    ptp = np.ptp(clean_segs, axis=-1)
    keep = finite & (ptp <= artefact_uv)
    window = signal.get_window(WINDOW, nperseg)
    freqs, pxx = signal.periodogram(
        clean_segs, fs=fs, window=window, detrend="constant", scaling="density", axis=-1
    )
    out = []
    lo = 0
    for part in parts:
        hi = lo + part.shape[1]
        # Each cut's segments as their own contiguous arrays, as one cut alone has them.
        keep_i = np.ascontiguousarray(keep[:, lo:hi])
        n_used = keep_i.sum(axis=1).astype(np.int64)
        pxx_i = pxx if len(parts) == 1 else np.ascontiguousarray(pxx[:, lo:hi])
        summed = np.einsum("csf,cs->cf", pxx_i, keep_i.astype(np.float64))
        with np.errstate(invalid="ignore", divide="ignore"):
            psd = np.where(n_used[:, None] > 0, summed / n_used[:, None], np.nan)
        out.append((freqs, psd, n_used, int(part.shape[1])))
        lo = hi
    return out


def _band_bins(
    freqs: FloatArray,
    names: tuple[str, ...],
    edges: tuple[tuple[float, float], ...],
    fs: float,
    nperseg: int,
) -> tuple[list[NDArray[np.bool_]], list[str]]:
    """Each band's frequency bins ``[lo, hi)``, and why it cannot be measured ("" if it can)."""
    nyq = fs / 2.0
    df = fs / nperseg
    band_reason: list[str] = []
    masks: list[NDArray[np.bool_]] = []
    for name, (lo, hi) in zip(names, edges, strict=True):
        mask = (freqs >= lo) & (freqs < hi)
        masks.append(mask)
        if hi > nyq:
            band_reason.append(f"band {name!r} upper edge {hi} Hz is above Nyquist {nyq} Hz")
        elif mask.sum() < 2:
            band_reason.append(f"band {name!r} holds fewer than 2 bins at df = {df:.3g} Hz")
        else:
            band_reason.append("")
    return masks, band_reason


def _integrate(
    freqs: FloatArray,
    psd: FloatArray,
    n_used: NDArray[np.int64],
    masks: list[NDArray[np.bool_]],
    band_reason: list[str],
    rejected_all: str,
) -> tuple[FloatArray, NDArray[np.bool_], tuple[tuple[str, ...], ...]]:
    """Band power (trapezoid over the band's bins) per channel and band, its validity and
    the reason where invalid (``rejected_all`` for a channel without a clean segment)."""
    n_ch = psd.shape[0]
    power = np.full((n_ch, len(masks)), np.nan)
    valid = np.zeros((n_ch, len(masks)), dtype=bool)
    reasons: list[tuple[str, ...]] = []
    for c in range(n_ch):
        row: list[str] = []
        for b, mask in enumerate(masks):
            if n_used[c] == 0:
                row.append(rejected_all)
            elif band_reason[b]:
                row.append(band_reason[b])
            else:
                power[c, b] = np.trapezoid(psd[c, mask], freqs[mask])
                valid[c, b] = True
                row.append("")
        reasons.append(tuple(row))
    return power, valid, tuple(reasons)


@dataclass(frozen=True)
class Record:
    """One EEG record to cut into stages: sample times ``times_s`` (n_samples,) s, strictly
    increasing at ``fs`` Hz; ``x`` (n_channels, n_samples) uV; ``stages`` stage name ->
    ``(t_start, t_end)`` s; ``channels`` the names of the rows of ``x``; ``line_hz`` the
    mains frequency of the notch (None: none)."""

    times_s: np.ndarray
    x: np.ndarray
    fs: float
    stages: Mapping[str, tuple[float, float]]
    channels: Sequence[str]
    line_hz: float | None = 50.0


def stage_band_power(
    times_s: np.ndarray,
    x: np.ndarray,
    fs: float,
    stages: Mapping[str, tuple[float, float]],
    channels: Sequence[str],
    line_hz: float | None = 50.0,
    *,
    bands: Mapping[str, tuple[float, float]] = vocabulary.EEG_BANDS,
    window_s: float = 2.0,
    overlap: float = 0.5,
    artefact_uv: float = 100.0,
) -> list[dict[str, Any]]:
    """Band power per stage, channel and band, long format.

    The whole record is preprocessed once, then each stage is cut as the samples with
    ``t_start <= t < t_end`` (``times_s`` strictly increasing, uniformly sampled at ``fs``;
    a gap inside a stage is not detected) and passed to ``band_power``.

    Args:
        times_s: sample times, shape ``(n_samples,)``, s.
        x: EEG, shape ``(n_channels, n_samples)``, microvolts.
        fs: sampling rate, Hz.
        stages: stage name (Baseline, Interaction, After) -> ``(t_start, t_end)``, s.
        channels: channel names in row order of ``x`` (Fz, Cz).
        line_hz: mains frequency for the notch (``None`` skips it).

    Returns:
        One dict per (stage, channel, band) with keys ``stage, channel, band, power``
        (uV^2, NaN if invalid), ``n_segments, n_rejected, valid, reason`` (``""`` if valid).
    """
    record = Record(times_s, x, fs, stages, channels, line_hz)
    return stage_band_powers(
        [record], bands=bands, window_s=window_s, overlap=overlap, artefact_uv=artefact_uv
    )[0]


def stage_band_powers(
    records: Sequence[Record],
    *,
    bands: Mapping[str, tuple[float, float]] = vocabulary.EEG_BANDS,
    window_s: float = 2.0,
    overlap: float = 0.5,
    artefact_uv: float = 100.0,
) -> list[list[dict[str, Any]]]:
    """:func:`stage_band_power` of each record, the same rows: each record is preprocessed
    by itself, and the Welch segments of every stage of the records of one rate go through
    one periodogram (a recording's episodes at once). ValueError names a bad record."""
    cuts: list[tuple[int, str, FloatArray]] = []  # (record, stage, its samples)
    for i, rec in enumerate(records):
        filtered = _preprocessed(rec)
        t = np.asarray(rec.times_s, dtype=np.float64)
        for stage, (t0, t1) in rec.stages.items():
            cuts.append((i, stage, filtered[:, (t >= t0) & (t < t1)]))
    results: dict[int, BandPowerResult] = {}
    for fs in dict.fromkeys(float(rec.fs) for rec in records):
        idx = [j for j, (i, _, _) in enumerate(cuts) if float(records[i].fs) == fs]
        done = _band_powers([cuts[j][2] for j in idx], fs, bands, window_s, overlap, artefact_uv)
        results.update(zip(idx, done, strict=True))
    out: list[list[dict[str, Any]]] = [[] for _ in records]
    for j, (i, stage, _) in enumerate(cuts):
        out[i] += _long_rows(stage, records[i].channels, results[j])
    return out


def _preprocessed(rec: Record) -> FloatArray:
    """The record checked and :func:`preprocess`-ed."""
    arr = _as_2d(rec.x)
    t = np.asarray(rec.times_s, dtype=np.float64)
    if t.ndim != 1 or t.shape[0] != arr.shape[1]:
        raise ValueError(f"times_s must have shape ({arr.shape[1]},), got {t.shape}")
    if t.size > 1 and not np.all(np.diff(t) > 0):
        raise ValueError("times_s must be strictly increasing")
    if len(rec.channels) != arr.shape[0]:
        raise ValueError(f"{len(rec.channels)} channel names for {arr.shape[0]} channels")
    for name, (t0, t1) in rec.stages.items():
        if not t1 > t0:
            raise ValueError(f"stage {name!r} must have t_end > t_start, got ({t0}, {t1})")
    return preprocess(arr, rec.fs, rec.line_hz)


def _long_rows(stage: str, channels: Sequence[str], res: BandPowerResult) -> list[dict[str, Any]]:
    """One stage's result in long format: a row per channel and band."""
    return [
        {
            "stage": stage,
            "channel": channel,
            "band": band,
            "power": float(res.power[c, b]),
            "n_segments": int(res.n_segments[c]),
            "n_rejected": int(res.n_rejected[c]),
            "valid": bool(res.valid[c, b]),
            "reason": res.reason[c][b],
        }
        for c, channel in enumerate(channels)
        for b, band in enumerate(res.bands)
    ]
