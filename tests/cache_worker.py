"""A render-farm worker for the shared-cache tests: some subpasses of one frame into a cache folder.

    python tests/cache_worker.py --frame F --only 0,2,4 -- scene.blend --subpasses 16 --samples 1 --cache DIR

The arguments after ``--`` are scripts/render.py's, parsed by its own parser into the same settings,
so the cache entry is the one ``render.py --cache DIR`` reads.  The worker renders only its share
(the job's ``only``) through the job interface: ``prepare_task``, a Cycles render, ``collect_task``
(which stores the subpass into the cache), printing ``stored k``.

Before rendering it prints ``ready`` and waits for a line on stdin, with the scene open and the
cache entry open (where version 1 read its manifest into memory): the test releases all workers
at once, so their stores overlap however the machine schedules them.
"""
import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))

import render  # noqa: E402  scripts/render.py, for its parser (it puts the repository on sys.path)
from addon.core import cli  # noqa: E402


def main() -> None:
    argv = sys.argv[1:]
    split = argv.index("--")
    own = argparse.ArgumentParser()
    own.add_argument("--frame", type=int, required=True)
    own.add_argument("--only", required=True, help="comma-separated subpass indices")
    mine = own.parse_args(argv[:split])
    args = render.build_parser().parse_args(argv[split + 1:])
    settings = cli.settings_from_args(args)

    import bpy
    from addon.blender.jobs import SubpassRender
    from addon.blender.scene_loading import apply_size_overrides, open_scene

    scene = open_scene(args.blend)
    apply_size_overrides(scene, args.resolution, args.percentage)
    only = [int(k) for k in mine.only.split(",")]
    with SubpassRender(scene, settings, cache_dir=args.cache, frame=mine.frame, only=only) as job:
        print("ready", flush=True)
        sys.stdin.readline()
        while (task := job.next_task()) is not None:
            job.prepare_task(task)
            bpy.ops.render.render(write_still=True)
            job.collect_task(task)
            print(f"stored {task.subpass}", flush=True)


if __name__ == "__main__":
    main()
