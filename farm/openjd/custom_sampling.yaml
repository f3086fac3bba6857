# Open Job Description template (the job format of AWS Deadline Cloud): Custom Sampling renders
# each frame's K subpasses in chunks (step Render, one task per frame and chunk start), then
# merges each frame's partials into its EXR (step Merge, after every Render task).
#   openjd run farm/openjd/custom_sampling.yaml --step Merge --run-dependencies \
#     -p SceneFile=/shots/a.blend -p ScriptsDir=/opt/custom_sampling/scripts \
#     -p PartialsDir=/render/a/partials -p OutputFile=/render/a/frame_####.exr -p Frames=1-24
# Renderer is the Blender executable (it runs render.py with -b SCENE --python), or a Python with
# the bpy module (it runs render.py SCENE).  Python runs these wrappers and merge.py: it needs
# numpy and OpenEXR, not Blender.  Use a PartialsDir of its own per job: Merge takes every
# partial of a frame found there (stale ones from another job are refused as mismatched).
specificationVersion: 'jobtemplate-2023-09'
name: Custom Sampling
parameterDefinitions:
- name: SceneFile
  type: PATH
  objectType: FILE
  dataFlow: IN
  description: The .blend file to render.
- name: ScriptsDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: IN
  description: The add-on's scripts/ folder (render.py, merge.py).
- name: PartialsDir
  type: PATH
  objectType: DIRECTORY
  dataFlow: OUT
  description: Folder for the partial sums (.npz); it must exist.
- name: OutputFile
  type: PATH
  objectType: FILE
  dataFlow: OUT
  description: Final EXR per frame; a run of '#' becomes the frame number.
- name: Frames
  type: STRING
  default: "1"
  description: Frame or inclusive range, e.g. 1-24.
- name: Subpasses
  type: INT
  default: 16
  minValue: 1
  description: Subpasses K per frame.
- name: Samples
  type: INT
  default: 4
  minValue: 1
  description: Cycles samples N per subpass.
- name: ChunkSize
  type: INT
  default: 4
  minValue: 1
  description: Subpasses per Render task.
- name: Pattern
  type: STRING
  default: best-candidate
- name: Seed
  type: INT
  default: 0
  minValue: 0
- name: Filter
  type: STRING
  default: mitchell
- name: Negative
  type: STRING
  default: keep
  allowedValues: [keep, clamp, compress]
- name: Renderer
  type: STRING
  default: blender
  description: Blender executable, or a Python with the bpy module.
- name: Python
  type: STRING
  default: python3
  description: Python (numpy, OpenEXR) for the wrappers and merge.py.
steps:
- name: Render
  parameterSpace:
    taskParameterDefinitions:
    - name: Frame
      type: INT
      range: "{{Param.Frames}}"
    - name: ChunkStart
      type: INT
      # Chunk starts 0, C, 2C, ... up to K; a start at K (when C divides K) renders nothing.
      range: "0-{{Param.Subpasses}}:{{Param.ChunkSize}}"
  script:
    actions:
      onRun:
        command: "{{Param.Python}}"
        args:
        - "{{Task.File.Render}}"
        - "{{Param.Renderer}}"
        - "{{Param.ScriptsDir}}"
        - "{{Param.SceneFile}}"
        - "{{Param.PartialsDir}}"
        - "{{Task.Param.Frame}}"
        - "{{Task.Param.ChunkStart}}"
        - "{{Param.ChunkSize}}"
        - "{{Param.Subpasses}}"
        - "{{Param.Samples}}"
        - "{{Param.Pattern}}"
        - "{{Param.Seed}}"
        - "{{Param.Filter}}"
        - "{{Param.Negative}}"
    embeddedFiles:
    - name: Render
      type: TEXT
      data: |
        # Format strings cannot do arithmetic, so the chunk end min(start + C, K) is computed here.
        import os, subprocess, sys
        (renderer, scripts, scene, partials, frame, start, chunk, k, n,
         pattern, seed, filt, negative) = sys.argv[1:]
        start, end = int(start), min(int(start) + int(chunk), int(k))
        if start >= end:
            print(f"chunk start {start} is past K = {k}: nothing to render")
            sys.exit(0)
        render = os.path.join(scripts, "render.py")
        flags = ["--pattern", pattern, "--seed", seed, "--subpasses", k, "--samples", n,
                 "--filter", filt, "--negative", negative, "--frames", frame,
                 "--only-subpasses", f"{start}:{end}", "--quiet",
                 "--partial", os.path.join(partials, f"frame_{int(frame):06d}_subpasses_{start:06d}.npz")]
        if os.path.basename(renderer).lower().startswith("blender"):
            cmd = [renderer, "-b", scene, "--python", render, "--"] + flags
        else:
            cmd = [renderer, render, scene] + flags
        print("running", cmd, flush=True)
        sys.exit(subprocess.call(cmd))
- name: Merge
  dependencies:
  - dependsOn: Render
  parameterSpace:
    taskParameterDefinitions:
    - name: Frame
      type: INT
      range: "{{Param.Frames}}"
  script:
    actions:
      onRun:
        command: "{{Param.Python}}"
        args:
        - "{{Task.File.Merge}}"
        - "{{Param.ScriptsDir}}"
        - "{{Param.PartialsDir}}"
        - "{{Param.OutputFile}}"
        - "{{Task.Param.Frame}}"
    embeddedFiles:
    - name: Merge
      type: TEXT
      data: |
        # The frame's partials (merge.py checks them: mismatched, overlapping or missing
        # subpasses are refused) and its output path, '#' as in render.py's --out.
        import glob, os, re, subprocess, sys
        scripts, partials, out, frame = sys.argv[1:]
        m = re.match(r"^(.*?)(#+)([^#]*)$", out)
        if m:
            out = m.group(1) + str(int(frame)).zfill(len(m.group(2))) + m.group(3)
        parts = sorted(glob.glob(os.path.join(glob.escape(partials), f"frame_{int(frame):06d}_subpasses_*.npz")))
        cmd = [sys.executable, os.path.join(scripts, "merge.py")] + parts + ["--out", out]
        print("running", cmd, flush=True)
        sys.exit(subprocess.call(cmd))
