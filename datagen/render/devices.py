"""Cycles compute devices: what this machine has, which to use, and setting a scene to it.

Devices are listed through the Cycles add-on preferences (`compute_device_type`,
`refresh_devices`, `devices`). `auto` takes OptiX, then CUDA, HIP, oneAPI, Metal, then the CPU.
`read_factory_settings` resets the preferences, so the choice is re-applied to every scene.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import bpy

from ..errors import DatagenError

log = logging.getLogger("datagen.render")
GPU_ORDER = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")
CHOICES = ("auto", "cpu", "cuda", "optix", "hip", "oneapi", "metal")


@dataclass
class Device:
    type: str                                      # "CPU" or a Cycles compute device type
    names: list[str] = field(default_factory=list)
    ids: list[str] = field(default_factory=list)   # Cycles device ids of the GPUs used

    def record(self) -> dict:
        return {"type": self.type, "names": self.names}

    def apply(self, scene) -> None:
        """Set the scene (and the preferences, reset by every factory-settings load) to this device."""
        if self.type == "CPU":
            scene.cycles.device = "CPU"
            return
        prefs = _prefs()
        prefs.compute_device_type = self.type
        prefs.refresh_devices()
        for d in prefs.devices:
            d.use = d.id in self.ids
        scene.cycles.device = "GPU"


def _prefs():
    return bpy.context.preferences.addons["cycles"].preferences


def available() -> dict[str, list[tuple[str, str]]]:
    """{type: [(id, name), ...]} for every GPU type this Blender build knows, plus CPU."""
    prefs = _prefs()
    known = {t[0] for t in prefs.get_device_types(bpy.context)}  # a dynamic enum: ask the add-on
    found: dict[str, list[tuple[str, str]]] = {}
    for t in GPU_ORDER:
        if t not in known:
            continue
        prefs.compute_device_type = t
        prefs.refresh_devices()
        found[t] = [(d.id, d.name) for d in prefs.devices if d.type == t]
    found["CPU"] = [(d.id, d.name) for d in prefs.devices if d.type == "CPU"] or [("CPU", "CPU")]
    prefs.compute_device_type = "NONE"
    return found


def describe(found: dict[str, list[tuple[str, str]]]) -> str:
    return "; ".join(f"{t}: {', '.join(n for _, n in devs)}" for t, devs in found.items() if devs)


def choose(requested: str, gpus: list[int] | None = None) -> Device:
    """The device to render on; a requested device that is not there is an error listing what is."""
    requested = requested.lower()
    if requested not in CHOICES:
        raise DatagenError(f"--device must be one of {', '.join(CHOICES)}, got '{requested}'")
    found = available()
    if requested == "cpu":
        kind = "CPU"
    elif requested == "auto":
        kind = next((t for t in GPU_ORDER if found.get(t)), "CPU")
    else:
        kind = requested.upper()
        if not found.get(kind):
            raise DatagenError(f"--device {requested}: no {kind} device on this machine (devices found: "
                               f"{describe(found)}); use --device auto or cpu")
    if kind == "CPU":
        if gpus:
            raise DatagenError(f"--gpus {','.join(map(str, gpus))}: this run renders on the CPU (--device {requested}), "
                               f"which has no GPU indices (devices found: {describe(found)}); drop --gpus, or name "
                               f"a GPU type with --device")
        dev = Device("CPU", [n for _, n in found["CPU"]])
    else:
        devs = found[kind]
        if gpus is not None:
            bad = [g for g in gpus if not 0 <= g < len(devs)]
            if bad:
                raise DatagenError(f"--gpus {','.join(map(str, gpus))}: this machine has {len(devs)} {kind} "
                                   f"device(s), numbered 0..{len(devs) - 1} ({', '.join(n for _, n in devs)})")
            devs = [devs[g] for g in gpus]
        dev = Device(kind, [n for _, n in devs], [i for i, _ in devs])
    log.info("rendering on %s (%s)", dev.type, ", ".join(dev.names))
    return dev
