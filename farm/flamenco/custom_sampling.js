// SPDX-License-Identifier: GPL-3.0-or-later
// Flamenco job type "Custom Sampling": per frame, render tasks over chunks of subpasses
// (scripts/render.py --only-subpasses A:B --partial P inside Blender), then one merge task
// (scripts/merge.py, plain Python, no Blender) that depends on that frame's render tasks.
// Install: copy this file into the Manager's scripts/ folder beside flamenco-manager and restart it.
// The `eval` fields are read from the scene by the Flamenco add-on at submit time.

const JOB_TYPE = {
  label: "Custom Sampling",
  description: "Cycles subpasses at subpixel offsets, rendered in chunks and merged per frame",
  settings: [
    { key: "frames", type: "string", required: true,
      eval: "f'{C.scene.frame_start}-{C.scene.frame_end}'",
      evalInfo: { showLinkButton: true, description: "Scene frame range" },
      description: "Frame or inclusive range to render, e.g. '1-24' or '7'" },
    { key: "pattern", type: "string", required: true, eval: "C.scene.custom_sampling.pattern",
      description: "Subpixel pattern" },
    { key: "seed", type: "int32", default: 0, eval: "C.scene.custom_sampling.seed",
      description: "Pattern seed" },
    { key: "filter", type: "string", required: true, eval: "C.scene.custom_sampling.filter",
      description: "Reconstruction filter" },
    { key: "radius", type: "float", default: 0, eval: "C.scene.custom_sampling.radius",
      description: "Filter radius in pixels (0: the filter's own)" },
    { key: "negative", type: "string", default: "keep", eval: "C.scene.custom_sampling.negative",
      description: "Negative-lobe policy: keep, clamp or compress" },
    { key: "subpasses", type: "int32", required: true, eval: "C.scene.custom_sampling.subpasses",
      description: "Subpasses K per frame" },
    { key: "samples", type: "int32", required: true, eval: "C.scene.custom_sampling.samples",
      description: "Cycles samples N per subpass" },
    { key: "chunk_size", type: "int32", default: 8, visible: "submission",
      description: "Subpasses per render task" },
    { key: "extra_args", type: "string", default: "", visible: "submission",
      description: "More render.py flags, space-separated (filter parameters: '--lanczos-tau 2')" },
    { key: "output_path", type: "string", subtype: "file_path", required: true,
      eval: "abspath(C.scene.custom_sampling.output_path)", visible: "submission",
      description: "Final EXR per frame; a run of '#' becomes the frame number" },
    { key: "scripts_dir", type: "string", subtype: "dir_path", required: true, visible: "submission",
      description: "The add-on's scripts/ folder as the Workers see it (render.py, merge.py)" },
    { key: "python", type: "string", default: "python3", visible: "submission",
      description: "Python with numpy and OpenEXR for merge.py (it needs no Blender)" },
    { key: "blendfile", type: "string", required: true, visible: "web",
      description: "Path of the .blend file to render" },
  ],
};

// Blender's convention, as addon/blender/output.frame_path: the last run of '#' becomes the
// zero-padded frame number; without '#', '_NNNN' goes before the extension.
function framePath(pattern, frame) {
  const m = pattern.match(/^(.*?)(#+)([^#]*)$/);
  if (m) return m[1] + String(frame).padStart(m[2].length, "0") + m[3];
  const dot = pattern.lastIndexOf(".");
  const stem = dot > pattern.lastIndexOf("/") ? pattern.slice(0, dot) : pattern;
  return stem + "_" + String(frame).padStart(4, "0") + pattern.slice(stem.length);
}

// frameChunker with a chunk size of 1 gives one string per frame ("7"); ranges would be "1-3".
function framesOf(text) {
  return frameChunker(text, 1).map((f) => parseInt(f, 10));
}

function subpassChunks(k, size) {
  const out = [];
  for (let a = 0; a < k; a += size) out.push([a, Math.min(a + size, k)]);
  return out;
}

function samplingArgs(s) {
  const args = ["--pattern", s.pattern, "--seed", String(s.seed), "--subpasses", String(s.subpasses),
                "--samples", String(s.samples), "--filter", s.filter, "--negative", s.negative];
  if (s.radius > 0) args.push("--radius", String(s.radius));
  return args.concat((s.extra_args || "").split(/\s+/).filter((a) => a.length > 0));
}

function compileJob(job) {
  const s = job.settings;
  if (!(s.subpasses >= 1)) throw `subpasses=${s.subpasses} must be at least 1`;
  if (!(s.chunk_size >= 1)) throw `chunk_size=${s.chunk_size} must be at least 1`;
  const renderScript = path.join(s.scripts_dir, "render.py");
  const mergeScript = path.join(s.scripts_dir, "merge.py");
  const finalDir = path.dirname(s.output_path);
  // Beside the final EXR: its folder must exist already, as for render.py --out.
  const partialDir = finalDir;
  for (const frame of framesOf(s.frames)) {
    const out = framePath(s.output_path, frame);
    const base = path.basename(out).replace(/\.exr$/i, "");
    const renderTasks = [];
    const partials = [];
    for (const [a, b] of subpassChunks(s.subpasses, s.chunk_size)) {
      const partial = path.join(partialDir, `${base}_subpasses_${a}-${b}.npz`);
      partials.push(partial);
      const task = author.Task(`render-${frame}-${a}-${b}`, "blender");
      task.addCommand(author.Command("blender-render", {
        exe: "{blender}",
        exeArgs: "{blenderArgs}",
        argsBefore: [],
        blendfile: s.blendfile,
        args: ["--python", renderScript, "--", ...samplingArgs(s), "--frames", String(frame),
               "--only-subpasses", `${a}:${b}`, "--partial", partial, "--quiet"],
      }));
      job.addTask(task);
      renderTasks.push(task);
    }
    const merge = author.Task(`merge-${frame}`, "misc");
    merge.addCommand(author.Command("exec", {
      exe: s.python,
      args: [mergeScript, ...partials, "--out", out],
    }));
    for (const t of renderTasks) merge.addDependency(t);
    job.addTask(merge);
  }
}
