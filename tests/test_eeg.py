"""Tests for EEG band power (scpipeline.ingest.eeg) and the synthetic EEG (scpipeline.synth.eeg)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from scpipeline.contract import vocabulary
from scpipeline.ingest import eeg
from scpipeline.synth import eeg as synth_eeg

FS = 250.0
CHANNELS = vocabulary.EEG_CHANNELS


def _sine(amp: float, f: float, duration_s: float, fs: float = FS) -> np.ndarray:
    t = np.arange(round(duration_s * fs)) / fs
    return amp * np.sin(2.0 * np.pi * f * t + 0.3)


def _power(rows: list[dict[str, object]], stage: str, channel: str, band: str) -> float:
    (p,) = [
        r["power"]
        for r in rows
        if r["stage"] == stage and r["channel"] == channel and r["band"] == band
    ]
    assert isinstance(p, float)
    return p


@pytest.mark.parametrize("fs", [250.0, 500.0, 1000.0])
def test_pure_alpha_sinusoid_gives_half_amplitude_squared(fs: float) -> None:
    amp = 10.0  # true power A^2 / 2 = 50 uV^2
    x = _sine(amp, 10.0, 60.0, fs)[None, :]
    res = eeg.band_power(x, fs)
    assert res.valid.all()
    assert res.band("alpha")[0] == pytest.approx(amp**2 / 2, rel=0.01)
    # Nothing leaks into the neighbouring bands (Hann side lobes are tiny).
    assert res.band("theta")[0] < 0.01 * amp**2 / 2
    assert res.band("beta")[0] < 0.01 * amp**2 / 2
    # The pre-filter passes 10 Hz unchanged.
    res_f = eeg.band_power(eeg.preprocess(x, fs), fs)
    assert res_f.band("alpha")[0] == pytest.approx(amp**2 / 2, rel=0.02)


def test_matches_scipy_welch_when_nothing_is_rejected() -> None:
    rng = np.random.default_rng(5)
    x = rng.standard_normal((2, 5000)) * 10.0
    res = eeg.band_power(x, FS, artefact_uv=np.inf)
    f, pxx = signal.welch(x, FS, nperseg=500, noverlap=250)
    np.testing.assert_allclose(res.freqs, f)
    np.testing.assert_allclose(res.psd, pxx, rtol=1e-10)
    lo, hi = vocabulary.EEG_BANDS["beta"]
    m = (f >= lo) & (f < hi)
    np.testing.assert_allclose(res.band("beta"), np.trapezoid(pxx[:, m], f[m]), rtol=1e-10)
    assert list(res.n_segments) == [19, 19]
    assert list(res.n_rejected) == [0, 0]


def test_half_open_bands_do_not_count_the_edge_twice() -> None:
    x = _sine(10.0, 8.0, 60.0)[None, :]  # exactly on the theta/alpha edge
    res = eeg.band_power(x, FS, {"a": (6.0, 8.0), "b": (8.0, 10.0)})
    f = res.freqs
    assert not np.any((f >= 6.0) & (f < 8.0) & (f >= 8.0))  # disjoint bin sets
    # The 8 Hz bin belongs to "b" only: "b" holds most of the power.
    assert res.power[0, 1] > 3 * res.power[0, 0]


def test_notch_removes_line_noise_and_keeps_beta() -> None:
    rng = np.random.default_rng(11)
    n = round(120 * FS)
    brain = rng.standard_normal((2, n)) * 5.0 + _sine(4.0, 20.0, 120.0)
    line = _sine(5.0, 50.0, 120.0)  # 12.5 uV^2 of mains
    bands = {"beta": vocabulary.EEG_BANDS["beta"], "line": (48.0, 52.0)}
    clean = eeg.band_power(eeg.preprocess(brain, FS), FS, bands)
    noisy = eeg.band_power(eeg.preprocess(brain + line, FS, line_hz=50.0), FS, bands)
    no_notch = eeg.band_power(eeg.preprocess(brain + line, FS, line_hz=None), FS, bands)
    np.testing.assert_allclose(noisy.band("beta"), clean.band("beta"), rtol=0.02)
    # Without the notch the 45 Hz band-pass alone leaves ~6 % of the mains (0.8 uV^2) ...
    assert np.all(no_notch.band("line") - clean.band("line") > 0.03 * 12.5)
    # ... with it, the residue is < 0.5 % of the injected mains power.
    assert np.all(np.abs(noisy.band("line") - clean.band("line")) < 0.005 * 12.5)


def test_notch_skipped_above_nyquist_and_short_signals_filter() -> None:
    x = np.random.default_rng(0).standard_normal((2, 400))
    y = eeg.preprocess(x, 80.0, line_hz=50.0)  # 50 Hz >= Nyquist 40 Hz: no notch, high-pass
    assert y.shape == x.shape and np.all(np.isfinite(y))
    short = eeg.preprocess(x[:, :10], FS)  # shorter than scipy's default padlen
    assert short.shape == (2, 10) and np.all(np.isfinite(short))
    assert eeg.preprocess(x[:, :0], FS).shape == (2, 0)
    with pytest.raises(ValueError, match="NaN"):
        eeg.preprocess(np.full((1, 100), np.nan), FS)


def test_blink_rejection_keeps_theta_at_fz() -> None:
    n = round(400 * FS)
    strain = np.zeros(n)
    # Same seed: blinks are drawn last, so the two records differ only by the blinks.
    clean = synth_eeg.synth_eeg(np.random.default_rng(3), FS, 400.0, strain, blink_rate_hz=0.0)
    blinky = synth_eeg.synth_eeg(np.random.default_rng(3), FS, 400.0, strain, blink_rate_hz=0.25)
    assert np.any(clean != blinky)
    xc, xb = eeg.preprocess(clean, FS), eeg.preprocess(blinky, FS)
    ref = eeg.band_power(xc, FS)
    rej = eeg.band_power(xb, FS)
    raw = eeg.band_power(xb, FS, artefact_uv=np.inf)
    assert ref.n_rejected[0] == 0  # clean synthetic EEG stays under 100 uV peak-to-peak
    assert rej.n_rejected[0] > 0.2 * (rej.n_segments[0] + rej.n_rejected[0])
    fz_theta = ref.band("theta")[0]
    assert abs(rej.band("theta")[0] / fz_theta - 1.0) < 0.10
    assert raw.band("theta")[0] > 2.0 * fz_theta
    assert raw.n_rejected[0] == 0


def test_all_segments_rejected_is_invalid_with_reason() -> None:
    x = np.vstack([_sine(80.0, 10.0, 20.0), _sine(10.0, 10.0, 20.0)])  # 160 uV p-p on ch 0
    res = eeg.band_power(x, FS)
    assert not res.valid[0].any() and res.valid[1].all()
    assert np.isnan(res.power[0]).all()
    assert res.n_segments[0] == 0 and res.n_rejected[0] == 19
    assert "rejected" in res.reason[0][0]
    assert res.reason[1] == ("", "", "")


def test_short_segment_is_invalid_with_reason() -> None:
    x = np.random.default_rng(1).standard_normal((2, 300))  # 1.2 s < 2 s window
    res = eeg.band_power(x, FS)
    assert not res.valid.any()
    assert np.isnan(res.power).all()
    assert "shorter than one window" in res.reason[1][2]
    assert list(res.n_segments) == [0, 0]


def test_band_above_nyquist_is_invalid() -> None:
    x = np.random.default_rng(1).standard_normal((1, 2000))
    res = eeg.band_power(x, 50.0)  # Nyquist 25 Hz < beta's 30 Hz
    assert res.valid[0, :2].all() and not res.valid[0, 2]
    assert "Nyquist" in res.reason[0][2]


def test_non_finite_segments_are_rejected() -> None:
    x = np.random.default_rng(2).standard_normal((1, 5000))
    x[0, 100] = np.nan
    res = eeg.band_power(x, FS)
    assert res.n_rejected[0] == 1  # only the first segment holds sample 100
    assert np.isfinite(res.power).all()


def test_stage_band_power_rows_complete() -> None:
    n = round(60 * FS)
    t = np.arange(n) / FS
    x = synth_eeg.synth_eeg(np.random.default_rng(0), FS, 60.0, np.zeros(n))
    stages = {"Baseline": (0.0, 30.0), "Interaction": (30.0, 59.0), "After": (59.0, 60.0)}
    rows = eeg.stage_band_power(t, x, FS, stages, CHANNELS)
    assert len(rows) == 3 * 2 * 3
    keys = {"stage", "channel", "band", "power", "n_segments", "n_rejected", "valid", "reason"}
    assert all(set(r) == keys for r in rows)
    combos = {(r["stage"], r["channel"], r["band"]) for r in rows}
    assert combos == {(s, c, b) for s in stages for c in CHANNELS for b in vocabulary.EEG_BANDS}
    after = [r for r in rows if r["stage"] == "After"]
    assert all(not r["valid"] and np.isnan(r["power"]) and r["reason"] for r in after)
    base = [r for r in rows if r["stage"] == "Baseline"]
    assert all(r["valid"] and r["power"] > 0 for r in base)
    assert all(r["n_segments"] + r["n_rejected"] == 29 for r in base)
    with pytest.raises(ValueError, match="channel names"):
        eeg.stage_band_power(t, x, FS, stages, ["Fz"])
    with pytest.raises(ValueError, match="increasing"):
        eeg.stage_band_power(t[::-1].copy(), x, FS, stages, CHANNELS)


def test_gain_ratio_on_synthetic_eeg_matches_the_model() -> None:
    """GR = (Pb - Pi) / Pb for strain 0 (Baseline) vs 0.8 (Interaction), 200 s each.

    Expected from the model's amplitude law (``expected_band_power``, background included,
    with the estimator's 0.5 Hz trapezoid edge). Tolerance 0.12 absolute: over 60 seeds the
    alpha GR error had mean 0.00, sd 0.034 (Fz, ~half the segments lost to blinks) and
    0.024 (Cz), max |error| 0.090; 0.12 is 3.5 sd at Fz.
    """
    duration = 400.0
    n = round(duration * FS)
    strain = np.zeros(n)
    strain[n // 2 :] = 0.8
    t = np.arange(n) / FS
    x = synth_eeg.synth_eeg(np.random.default_rng(2024), FS, duration, strain)
    stages = {"Baseline": (0.0, 200.0), "Interaction": (200.0, 400.0)}
    rows = eeg.stage_band_power(t, x, FS, stages, CHANNELS)
    for ch in CHANNELS:
        pb = _power(rows, "Baseline", ch, "alpha")
        pi = _power(rows, "Interaction", ch, "alpha")
        gr = (pb - pi) / pb
        eb = synth_eeg.expected_band_power(strain[: n // 2], "alpha", ch, df_hz=0.5)
        ei = synth_eeg.expected_band_power(strain[n // 2 :], "alpha", ch, df_hz=0.5)
        expected = (eb - ei) / eb
        assert 0.4 < expected < 0.6  # diluted by the strain-free background from 0.64
        assert gr > 0
        assert gr == pytest.approx(expected, abs=0.12)


def test_synth_deterministic_and_shaped() -> None:
    n = round(30 * FS)
    strain = np.linspace(0.0, 1.0, n)
    a = synth_eeg.synth_eeg(np.random.default_rng(7), FS, 30.0, strain)
    b = synth_eeg.synth_eeg(np.random.default_rng(7), FS, 30.0, strain)
    c = synth_eeg.synth_eeg(np.random.default_rng(8), FS, 30.0, strain)
    assert a.shape == (2, n) and a.dtype == np.float64
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_synth_blinks_at_fz_weaker_at_cz() -> None:
    n = round(200 * FS)
    clean = synth_eeg.synth_eeg(
        np.random.default_rng(4), FS, 200.0, np.zeros(n), line_hz=None, blink_rate_hz=0.0
    )
    blinky = synth_eeg.synth_eeg(np.random.default_rng(4), FS, 200.0, np.zeros(n), line_hz=None)
    blink = blinky - clean
    assert blink[0].max() >= 100.0 and blink[0].min() >= -1e-9
    np.testing.assert_allclose(blink[1], synth_eeg.BLINK_SCALE["Cz"] * blink[0], atol=1e-9)


def test_synth_strain_lowers_alpha_and_validates() -> None:
    n = round(120 * FS)
    lo = synth_eeg.synth_eeg(np.random.default_rng(9), FS, 120.0, np.zeros(n), blink_rate_hz=0)
    hi = synth_eeg.synth_eeg(np.random.default_rng(9), FS, 120.0, np.ones(n), blink_rate_hz=0)
    p_lo = eeg.band_power(eeg.preprocess(lo, FS), FS)
    p_hi = eeg.band_power(eeg.preprocess(hi, FS), FS)
    assert np.all(p_hi.power < p_lo.power)
    with pytest.raises(ValueError, match="shape"):
        synth_eeg.synth_eeg(np.random.default_rng(0), FS, 10.0, np.zeros(5))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        synth_eeg.synth_eeg(np.random.default_rng(0), FS, 1.0, np.full(250, 1.5))
