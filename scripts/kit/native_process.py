"""Native Cycles as a user runs it, one whole process: the baseline of the overhead benchmark.

    python scripts/kit/native_process.py scene.blend --resolution 320x240 --samples 64 \
        --out native.exr [--filter BLACKMAN_HARRIS --width 1.5] [--seed S] [--profile P.json]

What ``blender -b scene.blend -f 1`` does with Cycles' default pixel filter (Blackman-Harris 1.5)
and the scene's sampling pattern: import bpy, open the scene, render ``--samples`` per pixel with
adaptive sampling and denoising off (as in every subpass), and write a ZIP-compressed 32-bit EXR,
as scripts/render.py writes its output.  Persistent data stays as the scene has it: one render
per process gains nothing from it.  ``--profile`` writes the same stages as render.py's
``--profile``: process start and imports, scene open, Cycles' sync, path tracing and finish
(including Blender writing the EXR), from the same render callbacks.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import bpy  # noqa: E402

from addon.blender.command_line import process_age  # noqa: E402
from addon.blender.jobs.render_stages import StageClock  # noqa: E402
from addon.core import cli  # noqa: E402


def main(argv=None) -> int:
    age_at_main = process_age()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("blend")
    p.add_argument("--resolution", required=True, metavar="WxH")
    p.add_argument("--samples", type=int, required=True)
    p.add_argument("--filter", default="BLACKMAN_HARRIS", choices=("BLACKMAN_HARRIS", "GAUSSIAN", "BOX"))
    p.add_argument("--width", type=float, default=1.5)
    p.add_argument("--seed", type=int, default=None)
    p.add_argument("--out", required=True)
    p.add_argument("--profile", default=None)
    args = p.parse_args(cli.script_argv(argv))
    w, h = cli.parse_resolution(args.resolution)
    if args.samples < 1:
        raise SystemExit(f"native_process.py: error: --samples {args.samples} must be at least 1")
    stages = {"start_and_imports": age_at_main}
    t = time.perf_counter()
    bpy.ops.wm.open_mainfile(filepath=str(Path(args.blend).resolve()))
    stages["scene_open"] = time.perf_counter() - t
    scene = bpy.context.scene
    r, c = scene.render, scene.cycles
    r.resolution_x, r.resolution_y, r.resolution_percentage = w, h, 100
    c.samples = args.samples
    c.pixel_filter_type, c.filter_width = args.filter, args.width
    if args.seed is not None:
        c.seed = args.seed
    c.use_adaptive_sampling = False
    c.use_denoising = False
    for layer in scene.view_layers:
        layer.cycles.use_denoising = False
    r.use_compositing = r.use_sequencer = r.use_stamp = False
    r.use_file_extension = False
    im = r.image_settings
    if hasattr(im, "media_type"):
        im.media_type = "IMAGE"
    im.file_format, im.color_depth, im.exr_codec, im.color_mode = "OPEN_EXR", "32", "ZIP", "RGBA"
    r.filepath = str(Path(args.out).resolve())
    with StageClock() as clock:
        clock.mark()
        bpy.ops.render.render(write_still=True)
        stages.update(clock.split())
    if args.profile:
        Path(args.profile).write_text(json.dumps({"stages": stages}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
