"""Image statistics: each figure on images whose value is known, and the command on real folders."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.imstats import colourfulness, image_stats, noise_sigma, spectral_step, spectrum

from conftest import datagen


def _power_law_field(beta: float, seed: int, H: int = 192, W: int = 256) -> np.ndarray:
    """A grey random field whose power spectrum is exactly f^-beta (random phases), as 8-bit RGB."""
    rng = np.random.default_rng(seed)
    f = np.hypot(np.fft.fftfreq(W)[None], np.fft.fftfreq(H)[:, None])
    f[0, 0] = 1
    F = (rng.standard_normal((H, W)) + 1j * rng.standard_normal((H, W))) * f ** (-beta / 2)
    im = np.real(np.fft.ifft2(F))
    im = (im - im.min()) / (im.max() - im.min()) * 255
    return np.repeat(im[..., None], 3, -1).astype(np.uint8)


@pytest.mark.parametrize("beta", [2.0, 3.0])
def test_spectrum_slope_of_a_power_law_field(beta):
    """The fitted slope of an f^-beta field is -beta within 0.25 (8 seeds measured: within 0.12 of it,
    the window and 8-bit rounding included); its largest peak stays below 14 dB (8.8-11.3 measured: the
    largest of ~10^4 exponential ring samples), where a periodic pattern stands far above it."""
    for seed in (0, 1, 2):
        slope, peak = spectrum(_power_law_field(beta, seed))
        assert abs(slope + beta) < 0.25, (seed, slope)
        assert peak < 14, (seed, peak)
    y, x = np.mgrid[0:192, 0:256]
    checker = (((x // 16 + y // 16) % 2) * 200 + 20).astype(np.uint8)
    slope, peak = spectrum(np.stack([checker] * 3, -1))
    assert peak > 18 and slope > -1, (slope, peak)


def test_noise_sigma_measures_added_gaussian_noise():
    """The wavelet estimate adds in quadrature to what the clean image already shows: on a smooth f^-4
    field, sigma(image + N(0, s))^2 - sigma(image)^2 = s^2 within 15 % for s = 1.5, 3 and 6 (0-255)."""
    rng = np.random.default_rng(0)
    base = _power_law_field(4.0, 0, 240, 320).astype(float)
    s0 = noise_sigma(base.astype(np.uint8))
    for s in (1.5, 3.0, 6.0):
        noisy = np.clip(base + rng.normal(0, s, base.shape), 0, 255).round().astype(np.uint8)
        got = np.sqrt(max(noise_sigma(noisy) ** 2 - s0 ** 2, 0))
        assert abs(got - s) < 0.15 * s, (s, got, s0)


def test_spectral_step_finds_a_repeating_weave():
    """A natural-image-like f^-3 field rises by its rings' sampling noise only (measured 0.25); a weave of
    period 6-20 px at a tenth of its contrast puts a bump in the spectrum (0.7-1.7 measured)."""
    base = _power_law_field(3.0, 0, 240, 320).astype(float)
    plain = spectral_step(base.astype(np.uint8))
    y, x = np.mgrid[0:240, 0:320]
    for period in (6, 10, 20):
        weave = np.maximum(np.sin(2 * np.pi * x / period), np.sin(2 * np.pi * y / period))[..., None]
        step = spectral_step(np.clip(base + 12 * weave, 0, 255).astype(np.uint8))
        assert step > plain + 0.3 and step > 0.6, (period, step, plain)
    assert plain < 0.4, plain


def test_colourfulness_and_saturation_of_known_images():
    """Half pure red, half black: rg and yb are each half 0, half (255, 127.5), so colourfulness is
    1.3 * hypot(127.5, 63.75) = 185.3; half red, half grey: HSV saturation 0.5; grey: 0 and 0."""
    red_black = np.zeros((20, 20, 3), np.uint8)
    red_black[:10, :, 0] = 255
    assert abs(colourfulness(red_black) - 1.3 * np.hypot(127.5, 63.75)) < 1e-9
    red_grey = np.full((64, 64, 3), 128, np.uint8)
    red_grey[:32] = (255, 0, 0)
    assert abs(image_stats(red_grey)["saturation"] - 0.5) < 1e-9
    grey = _power_law_field(2.0, 0)
    s = image_stats(grey)
    assert s["saturation"] == 0 and s["colourfulness"] == 0


def test_image_stats_command_on_photos_and_a_folder(tmp_path):
    """`datagen image-stats` summarises skimage's photographs and a folder of images into a table and a
    JSON record; a set that is not NAME=SOURCE, or a folder without images, exits 2 naming it."""
    folder = tmp_path / "imgs"
    folder.mkdir()
    for seed in range(3):
        cv2.imwrite(str(folder / f"{seed}.png"), _power_law_field(2.5, seed))
    p = datagen("image-stats", "photos=skimage", f"fields={folder}", "--short-side", "192", "--out", tmp_path / "out")
    assert "| photos | 6 |" in p.stdout and "| fields | 3 |" in p.stdout, p.stdout
    res = json.loads((tmp_path / "out" / "image_stats.json").read_text())
    assert abs(res["fields"]["spectrum_slope"]["mean"] + 2.5) < 0.25
    assert -3.2 < res["photos"]["spectrum_slope"]["mean"] < -1.8 and res["photos"]["saturation"]["mean"] > 0.2
    p = datagen("image-stats", "photos", check=False)
    assert p.returncode == 2 and "'photos' is not NAME=SOURCE" in p.stderr, p.stderr
    (tmp_path / "empty").mkdir()
    p = datagen("image-stats", f"e={tmp_path / 'empty'}", check=False)
    assert p.returncode == 2 and "empty: no images" in p.stderr, p.stderr
