// Stands in for the Flamenco Manager's job compiler: loads a job type file, compiles one job with
// the settings given as JSON and prints the task graph as JSON on stdout.
//   node tests/farm/flamenco_harness.js farm/flamenco/custom_sampling.js '{"frames": "1-2", ...}'
// The stand-ins follow Flamenco's documented job-type API: author.Task(name, type) with
// addCommand/addDependency, author.Command(name, params), frameChunker(frames, size) and the
// POSIX `path` helpers (Flamenco compiles on the Manager with forward slashes).
"use strict";
const fs = require("fs");
const vm = require("vm");
const nodePath = require("path").posix;

function frameChunker(frames, size) {
  const all = [];
  for (const part of String(frames).split(",")) {
    const m = part.trim().match(/^(-?\d+)(?:\s*(?:-|\.\.)\s*(-?\d+))?$/);
    if (!m) throw `frames ${JSON.stringify(frames)}: cannot parse ${JSON.stringify(part)}`;
    const a = parseInt(m[1], 10), b = m[2] === undefined ? a : parseInt(m[2], 10);
    for (let f = a; f <= b; f++) all.push(f);
  }
  const chunks = [];
  for (let i = 0; i < all.length; i += size) {
    const c = all.slice(i, i + size);
    chunks.push(c.length === 1 ? `${c[0]}` : `${c[0]}-${c[c.length - 1]}`);
  }
  return chunks;
}

const author = {
  Task(name, type) {
    return {
      name, type, commands: [], dependencies: [],
      addCommand(c) { this.commands.push(c); },
      addDependency(t) { this.dependencies.push(t.name); },
    };
  },
  Command(name, params) { return { name, parameters: params }; },
};

const [jobTypeFile, settingsJson] = process.argv.slice(2);
const tasks = [];
const job = { settings: JSON.parse(settingsJson), addTask(t) { tasks.push(t); } };
const context = vm.createContext({ author, frameChunker, path: nodePath, print: console.error });
vm.runInContext(fs.readFileSync(jobTypeFile, "utf8") + "\nthis.JOB_TYPE = JOB_TYPE;", context,
                { filename: jobTypeFile });
context.compileJob(job);
const graph = tasks.map((t) => ({ name: t.name, type: t.type, commands: t.commands, dependencies: t.dependencies }));
process.stdout.write(JSON.stringify({ label: context.JOB_TYPE.label,
                                      settings: context.JOB_TYPE.settings.map((s) => s.key), tasks: graph }, null, 1));
