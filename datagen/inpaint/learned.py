"""The learned marker remover: a compact U-Net on crops around marker groups, trained on the twins.

Input per crop: a first guess (the crop with M0 grown by one pixel filled by OpenCV's Telea, about a
millisecond; region by region where the hole straddles an object's silhouette), the crop's RGB as it is,
the three marker masks M0 / M4 / M8 and the edges between the visible objects (10 channels; version 1
models have no regions and 9). Version 3 (14 channels) takes the model-albedo prior as the first guess
where it is known (the target's texture at its label pose, lit as the ring around the hole says:
`albedo.py`) and reads the region-wise fill as two more inputs beside a channel saying where the prior is
known. Output: a residual RGB added to the first guess. The guess gives the net a smooth fill of the marker to start from while the pixels around it
keep their values (a guess filling all of M4 started the ring M4 - M0 2 dB below the raw image there);
the untouched RGB shows the net the marker's shading and its shadow. The residual is blended back with a support weight that is 1 inside M8 and up
to `reach - feather` px from it, falls linearly to 0 at `reach` px, and is 0 beyond: the remover may
fix shadows and reflections next to a marker, and every pixel farther than `reach` from M8 is copied
byte for byte. The first layer works on 2x2 pixel blocks (pixel unshuffle) so no convolution runs at
full resolution: that, and running only on crops, is what makes it fast on a CPU. Markers larger than
the model's training markers (a high-resolution capture) are removed at the scale of those (`scale`).

Model files are `torch.save` of plain data (a config dict, tensors, training notes) and are opened
with `torch.load(weights_only=True)`, which refuses pickled objects: a model file cannot run code.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch
from torch import nn

from ..errors import DatagenError
from ..markers.masks import dilate
from .albedo import RING, albedo_guess
from .holes import MarkerMasks, mask_crops

FORMAT = "datagen-remover"
VERSION = 3
VERSIONS = (1, 2, 3)  # version 1 (no object regions) and 2 (no albedo prior) models still load and run
INPUTS_V1 = ["telea_m0d1", "rgb", "m0", "m4", "m8"]
INPUTS_V2 = ["telea_m0d1_regions", "rgb", "m0", "m4", "m8", "object_edges"]
# version 3: the first guess takes the albedo prior where it is known, and the region-wise fill moves to
# two channels of its own beside a channel saying where the prior is known
INPUTS = ["albedo_or_region_guess", "rgb", "m0", "m4", "m8", "object_edges", "region_guess", "albedo_known"]
# guess RGB + RGB + three masks (+ object edges) (+ the region-wise fill RGB and where the prior is known)
CHANNELS = {tuple(INPUTS_V1): 9, tuple(INPUTS_V2): 10, tuple(INPUTS): 14}
IN_CHANNELS = CHANNELS[tuple(INPUTS)]
DEFAULT_MODEL = Path(__file__).resolve().parent / "weights" / "remover.pt"
# widths of the four levels (1/2, 1/4, 1/8 of the crop); reach, feather and context in pixels
DEFAULT_CONFIG = {"format": FORMAT, "version": VERSION, "inputs": INPUTS, "widths": [24, 32, 48, 64],
                  "reach": 16, "feather": 6, "context": 12, "dilations": [4, 8], "element": "cross"}
ALIGN = 16  # pixel unshuffle (2) x three poolings (8)
# Training crops are scaled by 0.6-1.6 (remover_train.sample_crop), so a model knows markers up to 1.6x
# the median radius of its training markers (config `marker_radius_px`); an image whose markers are larger
# (a high-resolution capture, a close camera) is removed at the scale where they have that median radius.
RESCALE_ABOVE = 1.6
REGION_PAD = 8  # px of context around a part of the hole that the region-wise fill reads
# Crops are small: one intra-op thread runs them faster than two (no hand-off per layer) and is far
# less hurt by a busy CPU (measured on 2 cores: 2 threads 10x slower under load); parallelism comes
# from processes (study jobs, workers), as elsewhere in datagen.
INFER_THREADS = 1


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.ReLU(inplace=True))


class RemoverNet(nn.Module):
    """U-Net on 2x2 pixel blocks; the residual head starts at zero, so an untrained net changes nothing."""

    def __init__(self, widths=(24, 32, 48, 64), in_ch: int = IN_CHANNELS):
        super().__init__()
        w0, w1, w2, w3 = widths
        self.e0 = _block(4 * in_ch, w0)
        self.e1 = _block(w0, w1)
        self.e2 = _block(w1, w2)
        self.e3 = _block(w2, w3)
        self.d2 = nn.Sequential(nn.Conv2d(w3 + w2, w2, 3, padding=1), nn.ReLU(inplace=True))
        self.d1 = nn.Sequential(nn.Conv2d(w2 + w1, w1, 3, padding=1), nn.ReLU(inplace=True))
        self.d0 = nn.Sequential(nn.Conv2d(w1 + w0, w0, 3, padding=1), nn.ReLU(inplace=True))
        self.head = nn.Conv2d(w0, 12, 1)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: [B, C, H, W] (C: 9, 10 or 14 inputs) with H, W multiples of 16 -> residual [B, 3, H, W]."""
        up = nn.functional.interpolate
        a = self.e0(nn.functional.pixel_unshuffle(x, 2))
        b = self.e1(nn.functional.max_pool2d(a, 2))
        c = self.e2(nn.functional.max_pool2d(b, 2))
        d = self.e3(nn.functional.max_pool2d(c, 2))
        c = self.d2(torch.cat([up(d, scale_factor=2.0, mode="nearest"), c], 1))
        b = self.d1(torch.cat([up(c, scale_factor=2.0, mode="nearest"), b], 1))
        a = self.d0(torch.cat([up(b, scale_factor=2.0, mode="nearest"), a], 1))
        return nn.functional.pixel_shuffle(self.head(a), 2)


def support_weight(m8: np.ndarray, reach: int, feather: int) -> np.ndarray:
    """1 inside M8 and near it, linear down to 0 at `reach` px from M8 (L2 distance), 0 beyond."""
    d = cv2.distanceTransform((~m8).astype(np.uint8), cv2.DIST_L2, 5)
    return np.clip((reach - d) / max(feather, 1), 0.0, 1.0).astype(np.float32)


def uses_regions(config: dict) -> bool:
    """Whether a model reads the object regions (version 2 and 3 inputs)."""
    return "object_edges" in config.get("inputs", ())


def region_guess(rgb: np.ndarray, hole: np.ndarray, regions: np.ndarray | None) -> np.ndarray:
    """Telea over the hole; where a part of the hole straddles object regions (a marker at an object's
    silhouette: three quarters of the error the first model left inside M8 on a held-out scene), each
    region's share of it is filled from that region's pixels alone, so the silhouette runs on through the
    hole instead of being smeared (+0.7 dB inside the hole on 25 held-out ycbv5 images, +1.6 on that
    scene's five, before any learning). Each part
    is refilled in a small window around it: a marker's fill only reads pixels a few px away."""
    guess = cv2.inpaint(np.ascontiguousarray(rgb), hole.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    if regions is None:
        return guess
    n, lab, st, _ = cv2.connectedComponentsWithStats(hole.astype(np.uint8), connectivity=8)
    H, W = hole.shape
    for i in range(1, n):
        x, y, w, h = st[i, :4]
        y0, y1, x0, x1 = max(0, y - REGION_PAD), min(H, y + h + REGION_PAD), max(0, x - REGION_PAD), min(W, x + w + REGION_PAD)
        part, reg, sub = lab[y0:y1, x0:x1] == i, regions[y0:y1, x0:x1], hole[y0:y1, x0:x1]
        if len(np.unique(reg[dilate(part, 3, "square")])) < 2:  # one region around it: the plain fill stands
            continue
        img = np.ascontiguousarray(rgb[y0:y1, x0:x1])
        for label in np.unique(reg[part]):
            own = reg == label
            if (own & ~sub).sum() < 3:  # nothing of it to fill from: the plain fill stays
                continue
            fill = cv2.inpaint(img, (sub | ~own).astype(np.uint8), 3, cv2.INPAINT_TELEA)
            share = part & own
            guess[y0:y1, x0:x1][share] = fill[share]
    return guess


def object_edges(regions: np.ndarray | None, shape) -> np.ndarray:
    """1 on the borders between object regions (two pixels wide), 0 elsewhere and where none are known."""
    if regions is None:
        return np.zeros(shape, np.float32)
    r = regions.astype(np.float32)
    k = np.ones((3, 3), np.uint8)
    return (cv2.dilate(r, k) != cv2.erode(r, k)).astype(np.float32)


def net_input(rgb: np.ndarray, m0: np.ndarray, m4: np.ndarray, m8: np.ndarray, regions: np.ndarray | None = None,
              inputs=INPUTS, albedo: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """[C, H, W] float32: the first guess (Telea over M0 grown by a pixel, for its anti-aliased rim; by
    object region for version 2 and 3 models) and the RGB in [0, 1], then the masks as 0/1 and, for
    version 2 and 3, the object edges. `regions`: the markerless scene's visible objects as a label map
    (0: none; from the labels, `mask_visib/`), or None where they are not known (e.g. a capture without
    masks). For version 3, `albedo` is (sRGB map, known) from `albedo.albedo_map`: the first guess takes
    the prior where it is known, the region-wise fill follows as three more channels and then where the
    prior is known (None: nothing known; those channels repeat the first guess and are 0).
    Channels 0-2, the guess, are what the residual is added to."""
    hole = dilate(m0, 1, "square")
    v2 = "object_edges" in inputs
    if not hole.any():
        guess = rgb
    elif v2:
        guess = region_guess(rgb, hole, regions)
    else:
        guess = cv2.inpaint(np.ascontiguousarray(rgb), hole.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    chans = [guess.astype(np.float32) / 255.0, rgb.astype(np.float32) / 255.0, np.stack([m0, m4, m8], -1).astype(np.float32)]
    if v2:
        chans.append(object_edges(regions, m0.shape)[..., None])
    if "albedo_known" in inputs:  # the residual starts from the prior where it is known
        region, known = chans[0].copy(), np.zeros(m0.shape + (1,), np.float32)
        if albedo is not None and hole.any():
            g, k = albedo_guess(rgb, hole, albedo[0], albedo[1], regions)
            chans[0][k] = g[k] / 255.0
            known[k] = 1.0
        chans += [region, known]
    x = np.concatenate(chans, -1)
    return np.ascontiguousarray(x.transpose(2, 0, 1))


def marker_radius(m0: np.ndarray) -> float | None:
    """Median equivalent radius (px) of the visible markers' parts of 3 px or more; None without any."""
    n, _, st, _ = cv2.connectedComponentsWithStats(m0.astype(np.uint8), connectivity=8)
    r = [np.sqrt(a / np.pi) for a in st[1:, cv2.CC_STAT_AREA] if a >= 3]
    return float(np.median(r)) if r else None


def _aligned_box(y0, y1, x0, x1, H, W):
    """Grow a box to multiples of ALIGN, inside the image where it fits (more real context, less padding)."""
    out = []
    for a, b, n in ((y0, y1, H), (x0, x1, W)):
        size = min(-(-(b - a) // ALIGN) * ALIGN, n // ALIGN * ALIGN) if n >= ALIGN else b - a
        size = max(size, b - a)
        a = int(np.clip(a - (size - (b - a)) // 2, 0, max(0, n - size)))
        out += [a, min(n, a + size)]
    return out


class LearnedRemover:
    """The `learned` backend: removes markers, their shadows and reflections from one image at once."""

    def __init__(self, path: str | Path | None = None, device: str = "auto"):
        from ..pose.weights import pick_device
        self.path = Path(path) if path else DEFAULT_MODEL
        self.device = pick_device(device)
        self.net, self.config, self.training = load_remover(self.path, self.device)
        # channels-last: oneDNN's convolutions on crops run 15-20 % faster on a CPU than in NCHW
        self.net.eval().to(memory_format=torch.channels_last)
        self._last_scale = None

    def check_masks(self, dilations, element, where: Path) -> None:
        """The masks must be made as the model's training masks were (dilations and element)."""
        d = [n for n in dilations if n > 0][:2]
        if d != list(self.config["dilations"]) or element != self.config["element"]:
            raise DatagenError(f"{self.path}: trained on masks dilated {self.config['dilations']} "
                               f"({self.config['element']}), but {where} has dilations {dilations} ({element}); "
                               f"remake the masks with `datagen masks --dilations "
                               f"{','.join(map(str, self.config['dilations']))} --element {self.config['element']}` "
                               f"or train a remover on such masks")

    def __call__(self, img: np.ndarray, hole: np.ndarray) -> np.ndarray:
        raise DatagenError("the 'learned' backend removes markers from M0, M4 and M8 at once; it has no "
                           "single-hole passes (call it through `datagen inpaint`)")

    def remove(self, img: np.ndarray, masks: MarkerMasks) -> np.ndarray:
        """Pixels farther than `reach` from M8 are returned unchanged, byte for byte."""
        c = self.config
        out = img.copy()
        if not masks.m8.any():
            return out
        w_all = support_weight(masks.m8, c["reach"], c["feather"])
        s = self.scale(masks.m0)
        threads = torch.get_num_threads()
        if threads != INFER_THREADS:  # `datagen inpaint`'s image threads set it once for the call (no race)
            torch.set_num_threads(INFER_THREADS)
        try:
            if s < 1.0:
                self._rescaled(img, masks, w_all, out, s)
            else:
                self._crops(img, masks, w_all, out)
        finally:
            if threads != INFER_THREADS:
                torch.set_num_threads(threads)
        return out

    def scale(self, m0: np.ndarray) -> float:
        """1, or the factor that brings markers larger than the model knows to its training median radius
        (models without `marker_radius_px`, made before it was recorded, always run at 1)."""
        last = self._last_scale  # the prior's margin and the removal ask for the same image's scale
        if last is not None and last[0] is m0:
            return last[1]
        known, r = self.config.get("marker_radius_px"), marker_radius(m0)
        s = 1.0 if not known or r is None or r <= RESCALE_ABOVE * known else known / r
        self._last_scale = (m0, s)  # one tuple, swapped whole: image threads never see half of it
        return s

    def albedo_margin(self, m0: np.ndarray) -> int:
        """Px around M0 the albedo prior is cast with (`albedo.read_albedo`): the hole's pixel and the
        prior's light-fitting ring at the scale the model runs at (RING + 1 at scale 1)."""
        return int(np.ceil((RING + 2) / self.scale(m0))) - 1

    def _rescaled(self, img, masks, w_all, out, s: float) -> None:
        """Remove at scale `s` (< 1), then bring it back: inside the marker (M0 grown by the low-resolution
        pixel, feathered) the upsampled result; around it the image's own pixels plus the upsampled
        correction, so the ring keeps its full-resolution detail. Written only where the full-resolution
        support is, so far pixels stay byte-identical at any scale."""
        c = self.config
        H, W = masks.m0.shape
        h, w = max(1, round(H * s)), max(1, round(W * s))
        small = lambda a, interp: cv2.resize(a, (w, h), interpolation=interp)
        b = small(img, cv2.INTER_AREA)
        m0 = small(masks.m0.astype(np.float32), cv2.INTER_AREA) > 0.5
        (d4, d8), e = c["dilations"], c["element"]
        reg = small(masks.regions, cv2.INTER_NEAREST) if masks.regions is not None else None
        alb = None
        if masks.albedo is not None:
            alb = (small(masks.albedo[0], cv2.INTER_AREA),
                   small(masks.albedo[1].astype(np.float32), cv2.INTER_AREA) > 0.999)
        low = MarkerMasks(m0, dilate(m0, d4, e), dilate(m0, d8, e), reg, alb)
        lo = b.copy()
        if m0.any():
            self._crops(b, low, support_weight(low.m8, c["reach"], c["feather"]), lo)
        keep = w_all > 0  # the blend is computed on the support's pixels only, not the whole frame
        big = lambda a: cv2.resize(a, (W, H), interpolation=cv2.INTER_LINEAR)[keep].astype(np.float32)
        up = big(lo)
        k = int(np.ceil(1.0 / s))
        alpha = cv2.GaussianBlur(dilate(masks.m0, k + 1, "square").astype(np.float32), (0, 0), k / 2.0)
        alpha = np.maximum(alpha, masks.m0)[keep][:, None]
        o = alpha * up + (1.0 - alpha) * (img[keep].astype(np.float32) + w_all[keep][:, None] * (up - big(b)))
        out[keep] = np.clip(np.rint(o), 0, 255).astype(np.uint8)

    def _crops(self, img, masks, w_all, out) -> None:
        """Boxes around M8's parts with reach + context margins are merged until disjoint, so the support
        of a box's own markers lies in the box less its context: only those pixels are written from it."""
        c = self.config
        H, W = masks.m8.shape
        with torch.inference_mode():
            for box in mask_crops(masks.m8, c["reach"] + c["context"]):
                own = np.zeros((H, W), bool)
                own[box[0] + c["context"] * (box[0] > 0):box[1] - c["context"] * (box[1] < H),
                    box[2] + c["context"] * (box[2] > 0):box[3] - c["context"] * (box[3] < W)] = True
                y0, y1, x0, x1 = _aligned_box(*box, H, W)
                sl = (slice(y0, y1), slice(x0, x1))
                reg = masks.regions[sl] if masks.regions is not None else None
                alb = (masks.albedo[0][sl], masks.albedo[1][sl]) if masks.albedo is not None else None
                x = net_input(img[sl], masks.m0[sl], masks.m4[sl], masks.m8[sl], reg, c["inputs"], alb)
                ph, pw = (-x.shape[1]) % ALIGN, (-x.shape[2]) % ALIGN
                if ph or pw:
                    x = np.pad(x, ((0, 0), (0, ph), (0, pw)), mode="reflect" if min(x.shape[1:]) > 1 else "edge")
                xt = torch.from_numpy(x)[None].to(self.device).contiguous(memory_format=torch.channels_last)
                r = self.net(xt)[0, :, :y1 - y0, :x1 - x0]
                r = r.permute(1, 2, 0).float().cpu().numpy()
                w = w_all[sl][..., None]
                guess = x[:3, :y1 - y0, :x1 - x0].transpose(1, 2, 0)
                blended = 255.0 * (guess + w * r)
                res = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
                keep = (w[..., 0] > 0) & own[sl]
                out[sl][keep] = res[keep]


def _bad(path: Path, what: str) -> DatagenError:
    return DatagenError(f"{path}: {what}; it is not loaded as a marker remover (train one with "
                        f"`datagen train-remover DATASET --out MODEL`, or `make remover` for the default)")


def load_remover(path: Path, device) -> tuple[RemoverNet, dict, dict]:
    """Open a remover file: plain data only, the expected format, inputs and tensor shapes, or exit 2."""
    path = Path(path)
    if not path.is_file():
        if path == DEFAULT_MODEL:
            raise DatagenError(f"{path}: the default marker remover is not built; run `make remover` (or give "
                               f"--remover MODEL from `datagen train-remover`)")
        raise DatagenError(f"{path}: remover model file not found")
    from ..pose.weights import load_weights, non_finite
    try:  # the unpickling only, onto the CPU (the device was checked by the caller): a remover file is checked below
        blob = load_weights(path, "cpu", keys={}, finite=False)
    except DatagenError as e:  # the weights-only unpickler refused it: say why, not how to retrain a pose run
        why = str(e).split("(", 1)[-1].split(")")[0][:200]
        if why.startswith("no torch file"):  # a text file, an empty one: not something torch wrote
            raise _bad(path, why) from None
        raise _bad(path, f"not a weights-only model file: a pickle of Python objects, or corrupt ({why})") from None
    if not isinstance(blob, dict) or blob.get("format") != FORMAT or not isinstance(blob.get("config"), dict):
        raise _bad(path, f"not a {FORMAT} file (no 'format': '{FORMAT}' and config)")
    cfg = blob["config"]
    if cfg.get("version") not in VERSIONS:
        raise _bad(path, f"remover format version {cfg.get('version')}, this datagen reads {list(VERSIONS)}")
    if not isinstance(cfg.get("inputs"), list) or tuple(cfg["inputs"]) not in CHANNELS:
        raise _bad(path, f"a model for inputs {cfg.get('inputs')}, the learned backend gives {INPUTS} "
                         f"(or version 2's {INPUTS_V2}, or version 1's {INPUTS_V1})")
    missing = [k for k in ("widths", "reach", "feather", "context", "dilations", "element") if k not in cfg]
    if missing:
        raise _bad(path, f"config lacks {missing}")
    try:
        net = RemoverNet(tuple(int(w) for w in cfg["widths"]), in_ch=CHANNELS[tuple(cfg["inputs"])])
        net.load_state_dict(blob["state_dict"])
    except (RuntimeError, KeyError, TypeError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise _bad(path, f"weights do not fit the network its config describes ({first[:200]})") from None
    found = non_finite(blob["state_dict"])
    if found:  # NaN weights fill every marker with NaN, written as black
        where, bad, total = found
        raise _bad(path, f"tensor '{where}' holds {bad} NaN or infinite value(s) of {total} (a diverged or "
                         f"damaged training)")
    return net.to(device), cfg, blob.get("training", {})


def save_remover(path: Path, net: RemoverNet, config: dict, training: dict) -> None:
    """Atomic: a temporary file renamed into place."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    state = {k: v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    torch.save({"format": FORMAT, "config": config, "state_dict": state, "training": training}, tmp)
    tmp.replace(path)
