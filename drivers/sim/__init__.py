"""The plant stand-ins: the world (needle, tissue, probe stage), the ultrasound renderers and the
simulated tracker, with the ground truth that evaluation (never the controller) reads.

  axis.py            one simulated stage axis (drive position loop + mechanics)
  world.py           the bench physics: needle stage, bending, lag/slip, tissue motion, probe stage,
                     ground truth (no images, no files)
  script.py          open-loop insertion programs (the paper's three cases) that command the axes
  media.py           acoustic presets (phantom, tissue) and their per-sequence spread
  scan.py            probe geometry (linear, convex) and scan conversion: pixel <-> probe frame
  structures.py      tissue-fixed distractors in the Scene (reflectors, cysts, sheets, shadowers, tracks)
  imaging.py         domain randomisation: the documented imaging ranges and one sequence's draw
  distractors.py     seeded distractor placement around the path, probe sway and elevation drifts
  render.py          B-mode image formation from a world snapshot (the fast renderer)
  physics/           a physically based renderer (RF synthesis + delay-and-sum), evaluation only
  contact_sheets.py  docs/ contact sheets of the randomised renderer
  sequences.py       one sequence: set-up + seeded spread + the frame loop
  dataset_export.py  GOT-10k export, splits, contact sheet (`needle synth`)
  simulated_tracker.py  ground truth + the ways a tracker fails, behind the loop's tracker calls
  ground_truth.py    ground-truth tip sources for evaluation
  benchmark.py       `needle bench render`
  demo.py            open-loop simulator demo to a run folder (python -m needle.drivers.sim.demo)
"""
