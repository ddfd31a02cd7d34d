// SPDX-License-Identifier: GPL-3.0-or-later
// A Flamenco job type for FaceLight (docs/batch.md, "Flamenco"): each capture of the job goes
// through FaceLight's own command line on a worker, as the `batch` command runs it, one task per
// step: validate, calibrate (or a shared lights.json), fit, report. A capture's tasks depend on
// each other in that order; different captures run on different workers at once. Put this file
// in the Flamenco Manager's scripts/ folder; workers need FaceLight's venv (make venv) at the
// same path, or a Python with its requirements.

const JOB_TYPE = {
  label: "FaceLight Captures",
  description: "Calibrate, fit and report facial appearance captures with FaceLight",
  settings: [
    { key: "python", type: "string", required: true, default: "python3",
      description: "The Python that runs FaceLight on the workers (its venv's bin/python)" },
    { key: "facelight", type: "string", subtype: "dir_path", required: true,
      description: "The FaceLight checkout on the workers (holds facelight_addon/)" },
    { key: "captures", type: "string", required: true,
      description: "Capture folders, separated by ';'" },
    { key: "lights", type: "string", subtype: "file_path", default: "",
      description: "A shared lights.json for every capture (empty: calibrate each one)" },
    { key: "model", type: "string", default: "polarized",
      choices: ["baseline", "positional", "polarized", "full"],
      description: "Lighting model of the fit" },
    { key: "resolution", type: "int32", default: 512, description: "Map resolution (256..4096)" },
    { key: "holdout", type: "string", default: "",
      description: "Frames left out of the fit and scored, separated by ','" },
    { key: "out", type: "string", subtype: "dir_path", required: true,
      description: "Output folder: one sub-folder per capture" },
  ],
};

function captureName(path) {
  const parts = path.replace(/[\\/]+$/, "").split(/[\\/]/);
  return parts[parts.length - 1];
}

function facelightCommand(settings, args) {
  // FaceLight's command line from the checkout on the worker (no working folder or environment
  // to set: the checkout goes first on sys.path); a JSON array is a Python list literal
  const code = "import sys; sys.path.insert(0, " + JSON.stringify(settings.facelight) + "); " +
    "from facelight_addon.cli import main; sys.exit(main(" + JSON.stringify(args) + "))";
  return author.Command("exec", { exe: settings.python, args: ["-c", code] });
}

function stepTask(job, name, settings, args, after) {
  const task = author.Task(name, "misc");
  task.addCommand(facelightCommand(settings, args));
  if (after) {
    task.addDependency(after);
  }
  job.addTask(task);
  return task;
}

function compileJob(job) {
  const s = job.settings;
  const captures = s.captures.split(";").map((c) => c.trim()).filter((c) => c.length > 0);
  if (captures.length === 0) {
    throw "FaceLight: no capture folder given (settings.captures)";
  }
  const model = String(s.model);
  const R = Number(s.resolution);
  if (!(R >= 256 && R <= 4096 && (R & (R - 1)) === 0)) {
    throw "FaceLight: resolution must be a power of two in 256..4096";
  }
  for (const capture of captures) {
    const name = captureName(capture);
    const out = s.out + "/" + name;
    const lights = s.lights ? s.lights : out + "/lights.json";
    let last = stepTask(job, name + ": validate", s, ["validate", capture]);
    if (!s.lights) {
      last = stepTask(job, name + ": calibrate", s, ["calibrate", capture, "--out", lights], last);
    }
    const maps = out + "/maps_" + model + "_" + R;
    const fitArgs = ["fit", capture, "--lights", lights, "--model", model, "--resolution", String(R), "--out", maps];
    if (s.holdout) {
      fitArgs.push("--holdout", s.holdout);
    }
    last = stepTask(job, name + ": fit " + model + " " + R, s, fitArgs, last);
    stepTask(job, name + ": report", s,
      ["report", capture, "--out", out + "/report", "--lights", lights, "--fits", maps], last);
  }
}
