"""Image statistics that tell renders from photographs (plain numpy): how colourful, and how the power
spectrum falls.

Natural images have a radial power spectrum close to a power law, P(f) ~ f^slope with slope near -2
(-1.6 to -3 across scenes); repeating patterns put sharp peaks into it, and render noise flattens its
top. Saturated domain-randomised textures show as high saturation and colourfulness (Hasler and
Suesstrunk's metric, 2003: about 15 is "slightly colourful", 33 "moderately", 59 "highly").
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from skimage.color import rgb2gray, rgb2hsv

from .errors import DatagenError
from .bop.reader import IMAGE_EXTS
from .fileio import MAX_IMAGE_PIXELS, image_header_size, check_image_size, read_image

# skimage's bundled colour photographs of real scenes (no download): people, animals, objects, a room
SKIMAGE_PHOTOS = ("astronaut", "chelsea", "coffee", "rocket", "motorcycle_left", "motorcycle_right")
BAND = (4.0, 0.25)  # fitted band: 4 cycles per image to a quarter of the sampling rate (cycles per pixel)
# The band needs a short side of 64 px or more (4 cycles per image is then a sixteenth of the sampling rate,
# two octaves below the top of the band); below that the fit is noise or undefined.
MIN_SIDE = int(4 / BAND[1]) * 4
# The statistics take about 30 bytes per pixel (float64 HSV, a complex spectrum): an image is measured at
# full size up to 2^25 pixels (33.6 megapixels, e.g. 8192x4096); larger ones (up to MAX_IMAGE_PIXELS) with
# --short-side, which resizes each image right after it is decoded.
STATS_MAX_PIXELS = 2**25


def colourfulness(rgb: np.ndarray) -> float:
    """Hasler and Suesstrunk's colourfulness of an 8-bit RGB image."""
    x = rgb.astype(np.float64)
    rg = x[..., 0] - x[..., 1]
    yb = 0.5 * (x[..., 0] + x[..., 1]) - x[..., 2]
    return float(np.hypot(rg.std(), yb.std()) + 0.3 * np.hypot(rg.mean(), yb.mean()))


def spectrum(rgb: np.ndarray) -> tuple[float, float]:
    """The radial power spectrum's log-log slope over `BAND`, fitted to log-spaced ring means, and its
    largest peak: the most any one frequency stands above the mean of its ring (dB). Luminance, mean
    removed, under a Hann window (no edge cross)."""
    g = rgb2gray(rgb).astype(np.float64)
    H, W = g.shape
    if g.std() < 1e-6:
        return float("nan"), float("nan")  # a flat image has no spectrum to fit
    g = (g - g.mean()) * np.outer(np.hanning(H), np.hanning(W))
    P = np.abs(np.fft.fftshift(np.fft.fft2(g))) ** 2
    fy = np.fft.fftshift(np.fft.fftfreq(H))[:, None]
    fx = np.fft.fftshift(np.fft.fftfreq(W))[None, :]
    f = np.hypot(fx, fy)
    lo, hi = BAND[0] / min(H, W), BAND[1]
    edges = np.geomspace(lo, hi, 21)
    ring = np.digitize(f, edges) - 1  # -1 below the band, 20 above it
    inside = (ring >= 0) & (ring < 20)
    means = np.array([P[ring == k].mean() if (ring == k).any() else np.nan for k in range(20)])
    centres = np.sqrt(edges[:-1] * edges[1:])
    ok = np.isfinite(means) & (means > 0)
    if ok.sum() < 3:
        raise DatagenError(f"an image of {W}x{H} is too small for its spectrum (needs > {int(4 / BAND[1]) * 4} px)")
    slope = float(np.polyfit(np.log(centres[ok]), np.log(means[ok]), 1)[0])
    ratio = P[inside] / means[ring[inside]]
    peak = float(10 * np.log10(np.nanmax(ratio)))
    return slope, peak


def noise_sigma(rgb: np.ndarray) -> float:
    """Wavelet noise sigma on the 0-255 scale: skimage's estimate_sigma (the median absolute deviation
    of the finest diagonal wavelet band, / 0.6745), averaged over the colour channels. Real photographs
    of objects on tables (LM-O's test images) measure 0.7-1.5; Monte Carlo grain raises it (16 Cycles
    samples without a denoiser: about 4)."""
    from skimage.restoration import estimate_sigma
    return float(estimate_sigma(rgb.astype(np.float64), channel_axis=-1, average_sigmas=True))


STEP_RINGS = 32  # log-spaced rings over BAND for the spectral step


def spectral_step(rgb: np.ndarray) -> float:
    """The largest rise (natural log) of the radial power spectrum from one log-spaced ring to the next
    over BAND, on the grey image under a Hann window. A natural image's spectrum falls with frequency,
    so it rises only by the rings' sampling noise; a pattern that repeats at one scale (a weave, tiles,
    planks) puts a bump in it that this measures."""
    g = rgb2gray(rgb).astype(np.float64)
    H, W = g.shape
    if g.std() < 1e-6:
        return float("nan")
    g = (g - g.mean()) * np.outer(np.hanning(H), np.hanning(W))
    P = np.abs(np.fft.fft2(g)) ** 2
    f = np.hypot(np.fft.fftfreq(H)[:, None], np.fft.fftfreq(W)[None, :])
    edges = np.geomspace(BAND[0] / min(H, W), BAND[1], STEP_RINGS + 1)
    ring = np.digitize(f, edges) - 1
    inside = (ring >= 0) & (ring < STEP_RINGS)
    sums = np.bincount(ring[inside], P[inside], STEP_RINGS)
    counts = np.bincount(ring[inside], minlength=STEP_RINGS)
    ok = counts > 0
    lp = np.log(sums[ok] / counts[ok])
    return float(np.diff(lp).max()) if len(lp) > 1 else float("nan")


def as_rgb8(im: np.ndarray) -> np.ndarray:
    """Any image read from disk as 8-bit RGB: grey (with or without alpha) repeated, alpha dropped,
    16-bit scaled down."""
    if im.dtype == np.uint16:
        im = (im.astype(np.float64) / 257.0 + 0.5).astype(np.uint8)
    if im.ndim == 2:
        im = im[..., None]
    if im.shape[2] in (1, 2):
        im = np.repeat(im[..., :1], 3, -1)
    return np.ascontiguousarray(im[..., :3])


def image_stats(rgb: np.ndarray) -> dict[str, float]:
    slope, peak = spectrum(rgb)
    return {"saturation": float(rgb2hsv(rgb)[..., 1].mean()), "colourfulness": colourfulness(rgb),
            "spectrum_slope": slope, "spectrum_peak_db": peak, "noise_sigma": noise_sigma(rgb),
            "spectral_step": spectral_step(rgb)}


def _resized(rgb: np.ndarray, short_side: int | None) -> np.ndarray:
    import cv2
    if not short_side or min(rgb.shape[:2]) == short_side:
        return rgb
    s = short_side / min(rgb.shape[:2])
    size = (max(1, round(rgb.shape[1] * s)), max(1, round(rgb.shape[0] * s)))
    return cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)


def check_stats_image(path: Path, short_side: int | None = None) -> None:
    """From the header, before decoding: not larger than the statistics can take at full size (or, with
    --short-side, than datagen decodes at all), and large enough for the spectrum's band."""
    if short_side:
        check_image_size(path, MAX_IMAGE_PIXELS)
    else:
        check_image_size(path, STATS_MAX_PIXELS, "give --short-side (e.g. --short-side 480) to measure it resized, "
                         "or downscale it", f"the {STATS_MAX_PIXELS / 1e6:.1f} megapixels image-stats measures at "
                         f"full size")
    size = image_header_size(Path(path))
    if size and min(size) < MIN_SIDE:
        raise DatagenError(f"{path}: {size[0]}x{size[1]}, too small for image-stats: the power-spectrum fit needs "
                           f"a short side of {MIN_SIDE} px or more (its band starts at {BAND[0]:g} cycles per "
                           f"image); remove it from the set")


def image_set(source: str, n: int, short_side: int | None = None) -> list[tuple[str, np.ndarray]]:
    """Up to `n` images by name: `skimage` (its bundled photographs), a dataset root (the markerless
    rgb/ of every scene, in order), or a folder of images. Each file's size is checked from its header
    before it is decoded (`check_stats_image`); with `short_side` each is resized as it is read."""
    if source == "skimage":
        from skimage import data
        left, right, _ = data.stereo_motorcycle()
        photos = {"motorcycle_left": left, "motorcycle_right": right}
        return [(name, photos[name] if name in photos else getattr(data, name)()) for name in SKIMAGE_PHOTOS][:n]
    root = Path(source)
    if not root.is_dir():
        raise DatagenError(f"{root}: not a folder; give a dataset, a folder of images or 'skimage'")
    paths = [p for p in sorted(root.glob("*/*/rgb/*")) if p.suffix.lower() in IMAGE_EXTS] or \
        [p for p in sorted(root.iterdir()) if p.suffix.lower() in IMAGE_EXTS]
    if not paths:
        raise DatagenError(f"{root}: no images (looked for a dataset's */*/rgb/ and images in the folder)")
    for p in paths[:n]:  # every header before any decoding
        check_stats_image(p, short_side)
    return [(str(p.relative_to(root)), _resized(as_rgb8(read_image(p, unchanged=True)), short_side))
            for p in paths[:n]]


def summarise(sets: dict[str, str], n: int = 50, short_side: int | None = None) -> dict[str, dict]:
    """Per set: the number of images and each statistic's mean and standard deviation (photos resized
    to `short_side` first, so the fitted band covers the same image scales)."""
    out = {}
    for name, source in sets.items():
        ims = image_set(source, n, short_side)
        rows = [image_stats(_resized(im, short_side)) for _, im in ims]
        if all(np.isnan(r["spectrum_slope"]) for r in rows):
            raise DatagenError(f"image-stats: every image of set '{name}' ({source}) is flat (one colour), so it has "
                               f"no power spectrum to fit; give a set with texture (the first: {ims[0][0]})")
        out[name] = {"images": len(rows), "source": source,  # flat images (no spectrum) count out of its figures
                     **{k: {"mean": float(np.nanmean([r[k] for r in rows])), "std": float(np.nanstd([r[k] for r in rows]))}
                        for k in rows[0]}}
    return out


def table(summary: dict[str, dict]) -> str:
    keys = ("saturation", "colourfulness", "spectrum_slope", "spectrum_peak_db", "noise_sigma", "spectral_step")
    lines = ["| set | images | " + " | ".join(keys) + " |", "|---|---|" + "---|" * len(keys)]
    for name, s in summary.items():
        lines.append(f"| {name} | {s['images']} | " +
                     " | ".join(f"{s[k]['mean']:.3g} ± {s[k]['std']:.2g}" for k in keys) + " |")
    return "\n".join(lines)
