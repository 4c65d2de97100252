"""Synthetic EEG at Fz and Cz for the demo study: a documented response model.

The signal of channel ``c`` (microvolts) is

    x_c(t) = g * (pink_c(t) + sum_band A_c,band * env_band(t) * (1 - K_band * s(t))
                                               * sin(phase_band(t)))
             + line_c(t) + BLINK_SCALE_c * blinks(t)

with ``g = subject_gain`` and ``s(t)`` the strain in ``[0, 1]`` (0 relaxed, 1 maximally
stressed). Band power *drops* with strain: positive emotion raises theta, alpha and beta
power (Cao et al., as cited by the paper), so stress lowers them. The strain law is ours,
not the paper's; the constants below are the demo model's assumptions.

Constants (every one used by ``synth_eeg``):

- Background ``pink_c``: one-sided PSD ``S(f) = PINK_C_UV2 / max(f, PINK_F0_HZ)`` uV^2/Hz
  (1/f, exponent 1, flat below 0.5 Hz, 0 at DC), made by FFT shaping: the spectrum of
  white Gaussian noise is drawn directly in the frequency domain, multiplied by
  ``sqrt(S(f) fs / 2)`` and inverse-transformed at a fast FFT length, then cut to the
  record (the gain is exact, not renormalised to the sample, so the expected spectrum is
  ``S``). With ``PINK_C_UV2 = 15`` the 0.5-45 Hz background is about 8 uV RMS and the
  in-band powers are ``c ln(hi / lo)``: theta 10.4, alpha 7.3, beta 12.5 uV^2.
  The channels' backgrounds have correlation ``PINK_SHARED = 0.6`` (volume conduction;
  independent pink rows mixed by the Cholesky factor of the equicorrelation matrix). The
  background does not depend on strain.
- Oscillations, one generator per band shared by all channels (so Fz and Cz are coherent)
  with per-channel amplitudes ``AMP_UV`` (peak, uV): Fz theta 5, alpha 6, beta 2.5 (frontal
  midline theta); Cz theta 4, alpha 8, beta 3. Other channel names get ``AMP_UV["Cz"]``.
  Centre frequencies ``BAND_HZ``: theta 6, beta 20; alpha at ``alpha_hz`` (the subject's
  individual alpha frequency, default 10, drawn per subject by the caller).
- Slowly varying amplitude ``env_band = max(1 + ENV_DEPTH * u, 0)``, ``u`` unit-variance
  Gaussian noise low-passed with a Gaussian of width ``ENV_BW_HZ = 0.3`` Hz (correlation
  time about 1 s); ``ENV_DEPTH = 0.25`` so ``E[env^2] = 1 + 0.25^2``.
- Instantaneous frequency ``f_band + FREQ_JITTER_HZ * v`` with ``v`` the same kind of slow
  unit noise (width ``FREQ_JITTER_BW_HZ = 0.2`` Hz), ``FREQ_JITTER_HZ = 0.25``: peaks about
  1 Hz wide, well inside their bands; random start phase. Both slow noises are generated
  at ``SLOW_RATE_HZ = 20`` Hz and linearly interpolated to ``fs`` (speed).
- Strain law: amplitude factor ``1 - K_band * s`` with ``K_STRAIN`` theta 0.25, alpha 0.5,
  beta 0.3. The oscillatory power of a stage therefore scales with ``mean((1 - K s)^2)``;
  at ``s = 0.8`` alpha falls to 0.36 of baseline (10 -> 6 uV, GR 0.64 for the oscillation
  alone, as in the design notes). ``expected_band_power`` gives the model's expected band
  power including the background, from which the expected GR follows.
- Mains: ``LINE_UV = 3`` uV peak sine at ``line_hz`` (random phase per channel), skipped if
  ``line_hz`` is None or at or above Nyquist. Not scaled by ``subject_gain``.
- Blinks: a Poisson process of rate ``blink_rate_hz`` (uniform onsets over the record),
  each a positive Hann-shaped bump of ``BLINK_DURATION_S = 0.3`` s with peak drawn
  uniformly from ``BLINK_UV = (100, 300)`` uV at Fz. EOG falls off with distance from the
  eyes, so Cz carries a weaker copy, ``BLINK_SCALE = {"Fz": 1.0, "Cz": 0.3}`` (30-90 uV:
  some of these pass a 100 uV peak-to-peak rejection and leak into delta/theta at Cz: on
  60 seeds Cz baseline theta came out ~10 % above ``expected_band_power``); other
  channels 0. Not scaled by ``subject_gain``.

Determinism: all randomness comes from the ``rng`` passed in, drawn in a fixed order
(background spectrum, slow noises, start phases, mains phases, then blinks), so the same
seed gives the same array bit for bit, and changing only ``blink_rate_hz`` leaves the
rest of the signal unchanged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy import fft as sp_fft

from scpipeline.contract import vocabulary

FloatArray = NDArray[np.float64]

PINK_C_UV2 = 15.0
PINK_F0_HZ = 0.5
PINK_SHARED = 0.6
BAND_HZ: dict[str, float] = {"theta": 6.0, "alpha": 10.0, "beta": 20.0}
AMP_UV: dict[str, dict[str, float]] = {
    "Fz": {"theta": 5.0, "alpha": 6.0, "beta": 2.5},
    "Cz": {"theta": 4.0, "alpha": 8.0, "beta": 3.0},
}
K_STRAIN: dict[str, float] = {"theta": 0.25, "alpha": 0.5, "beta": 0.3}
ENV_DEPTH = 0.25
ENV_BW_HZ = 0.3
FREQ_JITTER_HZ = 0.25
FREQ_JITTER_BW_HZ = 0.2
SLOW_RATE_HZ = 20.0
LINE_UV = 3.0
BLINK_UV: tuple[float, float] = (100.0, 300.0)
BLINK_DURATION_S = 0.3
BLINK_SCALE: dict[str, float] = {"Fz": 1.0, "Cz": 0.3}


def _amplitudes(channel: str) -> dict[str, float]:
    return AMP_UV.get(channel, AMP_UV["Cz"])


def _slow_noise(white: FloatArray, rate_hz: float, bw_hz: float) -> FloatArray:
    """Low-pass rows of white N(0, 1) noise with a Gaussian gain, to exactly unit variance."""
    n = white.shape[-1]
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    gain = np.exp(-0.5 * (f / bw_hz) ** 2)
    gain[0] = 0.0  # zero mean
    # Variance of irfft(rfft(w) * gain) for unit white w: sum over the full spectrum / n.
    full = 2.0 * np.sum(gain[1:] ** 2) - (gain[-1] ** 2 if n % 2 == 0 else 0.0)
    gain /= np.sqrt(full / n)
    return np.fft.irfft(np.fft.rfft(white, axis=-1) * gain, n=n, axis=-1)


def _pink(normal: FloatArray, fs: float, n: int, mix: FloatArray) -> FloatArray:
    """Rows of Gaussian noise with the one-sided PSD PINK_C_UV2 / max(f, f0), uV.

    ``normal`` has shape ``(rows, n // 2 + 1, 2)``: the real and imaginary parts of the
    spectrum of white unit-variance noise are drawn directly (each of variance n / 2; the
    Nyquist bin of an even n is real with variance n), which skips a forward FFT. ``mix``
    ``(rows, rows)`` mixes the rows (applied to the spectra: linear, so the same thing).
    """
    f = np.fft.rfftfreq(n, d=1.0 / fs)
    spec = (normal[..., 0] + 1j * normal[..., 1]) * np.sqrt(n / 2.0)
    if n % 2 == 0:
        spec[:, -1] = normal[:, -1, 0] * np.sqrt(n)
    # White noise of unit variance has one-sided PSD 2 / fs; |H|^2 = S(f) fs / 2.
    gain = np.sqrt(PINK_C_UV2 / np.maximum(f, PINK_F0_HZ) * fs / 2.0)
    gain[0] = 0.0
    spec *= gain
    return np.fft.irfft(np.einsum("ij,jf->if", mix, spec), n=n, axis=-1)


def synth_eeg(
    rng: np.random.Generator,
    fs: float,
    duration_s: float,
    strain: np.ndarray,
    *,
    channels: Sequence[str] = vocabulary.EEG_CHANNELS,
    line_hz: float | None = 50.0,
    blink_rate_hz: float = 0.25,
    subject_gain: float = 1.0,
    alpha_hz: float = BAND_HZ["alpha"],
) -> FloatArray:
    """Synthetic EEG in microvolts, shape ``(len(channels), round(duration_s * fs))``.

    Args:
        rng: the caller's seeded generator (the only source of randomness).
        fs: sampling rate, Hz.
        duration_s: record length, s.
        strain: how stressed the subject is at each sample, shape ``(n_samples,)``, in
            ``[0, 1]``.
        channels: channel names; blink coupling and amplitudes follow ``BLINK_SCALE`` and
            ``AMP_UV`` (see the module docstring).
        line_hz: mains frequency, or ``None`` for no line noise.
        blink_rate_hz: mean blink rate, 1/s (0 for none).
        subject_gain: scales the brain signal (background and oscillations), not mains or
            blinks; e.g. skull and skin conductance differences between subjects.
        alpha_hz: the subject's individual alpha frequency, Hz, in ``[8.5, 12.5]``.
    """
    if not np.isfinite(fs) or fs <= 0:
        raise ValueError(f"fs must be positive, got {fs}")
    n = round(duration_s * fs)
    if n < 1:
        raise ValueError(f"duration_s * fs must give at least one sample, got {n}")
    s = np.asarray(strain, dtype=np.float64)
    if s.shape != (n,):
        raise ValueError(f"strain must have shape ({n},), got {s.shape}")
    if not np.all((s >= 0.0) & (s <= 1.0)):
        raise ValueError("strain must be finite and in [0, 1]")
    if not 8.5 <= alpha_hz <= 12.5:
        raise ValueError(f"alpha_hz must be in [8.5, 12.5], got {alpha_hz}")
    if subject_gain <= 0 or blink_rate_hz < 0:
        raise ValueError("subject_gain must be > 0 and blink_rate_hz >= 0")
    n_ch = len(channels)
    n_b = len(vocabulary.EEG_BANDS)

    # Background: pink noise per channel, drawn in the frequency domain, mixed to
    # inter-channel correlation PINK_SHARED (Cholesky factor of the equicorrelation matrix).
    corr = np.full((n_ch, n_ch), PINK_SHARED)
    np.fill_diagonal(corr, 1.0)
    # Made at a fast FFT length and cut to n (a window of a stationary process is stationary).
    n_fft = sp_fft.next_fast_len(n, real=True)
    normal = rng.standard_normal((n_ch, n_fft // 2 + 1, 2))
    background = _pink(normal, fs, n_fft, np.linalg.cholesky(corr))[:, :n]
    # Slow envelopes and frequency jitters live below ~1 Hz: make them at SLOW_RATE_HZ and
    # interpolate linearly to fs (cheap; variance preserved to well under 1 %).
    t = np.arange(n) / fs
    n_slow = sp_fft.next_fast_len(int(np.ceil(n / fs * SLOW_RATE_HZ)) + 2, real=True)
    t_slow = np.arange(n_slow) / SLOW_RATE_HZ
    white = rng.standard_normal((2 * n_b, n_slow))
    slow = np.concatenate(
        [
            _slow_noise(white[:n_b], SLOW_RATE_HZ, ENV_BW_HZ),
            _slow_noise(white[n_b:], SLOW_RATE_HZ, FREQ_JITTER_BW_HZ),
        ]
    )
    slow_full = np.stack([np.interp(t, t_slow, row) for row in slow])
    env = np.maximum(1.0 + ENV_DEPTH * slow_full[:n_b], 0.0)
    jitter = slow_full[n_b:]

    centre = np.array([alpha_hz if b == "alpha" else BAND_HZ[b] for b in vocabulary.EEG_BANDS])
    inst_f = centre[:, None] + FREQ_JITTER_HZ * jitter
    phase0 = rng.uniform(0.0, 2.0 * np.pi, size=n_b)
    phase = phase0[:, None] + 2.0 * np.pi * np.cumsum(inst_f, axis=-1) / fs
    k = np.array([K_STRAIN[b] for b in vocabulary.EEG_BANDS])
    osc = 1.0 - k[:, None] * s[None, :]  # (n_bands, n), built in place
    osc *= env
    osc *= np.sin(phase, out=phase)
    amp = np.array(
        [[_amplitudes(c)[b] for b in vocabulary.EEG_BANDS] for c in channels]
    )  # (n_ch, n_b)
    x = subject_gain * (background + amp @ osc)

    line_phase = rng.uniform(0.0, 2.0 * np.pi, size=n_ch)
    if line_hz is not None and 0.0 < line_hz < fs / 2.0:
        x += LINE_UV * np.sin(2.0 * np.pi * line_hz * t[None, :] + line_phase[:, None])

    n_blinks = int(rng.poisson(blink_rate_hz * duration_s))
    onsets = rng.integers(0, n, size=n_blinks)
    peaks = rng.uniform(BLINK_UV[0], BLINK_UV[1], size=n_blinks)
    scale = np.array([BLINK_SCALE.get(c, 0.0) for c in channels])
    if n_blinks and np.any(scale):
        impulses = np.zeros(n)
        np.add.at(impulses, onsets, peaks)
        width = max(round(BLINK_DURATION_S * fs), 3)
        kernel = np.sin(np.pi * np.arange(width) / (width - 1)) ** 2  # Hann, peak 1
        blinks = np.convolve(impulses, kernel)[:n]
        x += scale[:, None] * blinks[None, :]
    return np.asarray(x, dtype=np.float64)


def expected_band_power(
    strain: np.ndarray,
    band: str,
    channel: str,
    *,
    subject_gain: float = 1.0,
    df_hz: float = 0.0,
) -> float:
    """The model's expected brain band power over a stage, uV^2 (no mains, no blinks).

    ``g^2 * (PINK_C_UV2 * ln((hi - df) / lo) + A^2 / 2 * (1 + ENV_DEPTH^2) * mean((1 - K s)^2))``
    with the band edges of ``vocabulary.EEG_BANDS`` (``lo >= PINK_F0_HZ``), ``A`` and ``K``
    the channel's amplitude and the band's strain slope, ``s`` the stage's strain samples.
    ``df_hz = 0`` gives the continuous-spectrum value; pass the estimator's resolution
    (``fs / nperseg``, 0.5 Hz by default) to mimic its half-open trapezoid, which ends the
    flat background at ``hi - df`` (see ``scpipeline.ingest.eeg``).
    """
    lo, hi = vocabulary.EEG_BANDS[band]
    s = np.asarray(strain, dtype=np.float64)
    bg = PINK_C_UV2 * np.log((hi - df_hz) / lo)
    a = _amplitudes(channel)[band]
    osc = a**2 / 2.0 * (1.0 + ENV_DEPTH**2) * float(np.mean((1.0 - K_STRAIN[band] * s) ** 2))
    return float(subject_gain**2 * (bg + osc))
