"""`datagen bench`: measured speed of the stages, reported as rates and per-stage breakdowns.

Timing belongs here, not in tests. The render breakdown is read from the dataset's own
scene_timings.json (written while rendering); masks and inpainting are timed here on its images
(`dataset`); `renders` renders its own small datasets to compare settings; `report` runs them all and
writes bench.json and bench.md.
"""
from .dataset import (bench_image_noise, bench_inpaint_command, bench_masks_inpaint, bench_raycast_labels,
                      bench_remover_cores, bench_render)
from .renders import (STYLES, bench_denoise, bench_memory, bench_persistent, bench_remover_markers, bench_scaling,
                      bench_styles, bench_twins, twin_bound)
from .report import markdown, run_bench

__all__ = ["STYLES", "bench_denoise", "bench_image_noise", "bench_inpaint_command", "bench_masks_inpaint",
           "bench_memory", "bench_persistent", "bench_raycast_labels", "bench_remover_cores", "bench_remover_markers",
           "bench_render", "bench_scaling", "bench_styles", "bench_twins", "markdown", "run_bench", "twin_bound"]
