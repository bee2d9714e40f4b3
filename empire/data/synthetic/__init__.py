"""Procedural recordings in exactly EgoDex's on-disk format, with ground-truth annotations.

    python -m empire.data.synthetic --out DIR --recordings N --seed S [--width W --height H]

Writes `DIR/<split>/<task>/<i>.hdf5` + `<i>.mp4` (same groups, 69 transform names, shapes,
dtypes and attributes as EgoDex; intrinsics are EgoDex's scaled to the video size) and
`DIR/annotations.jsonl`, one line per forecasting window with the paper's caption format and a
`<cot>` plan (docs/SYNTHETIC.md). Deterministic for a seed.

The scene is a tabletop seen from a head-mounted camera: rendered objects and two animated
ARKit-style hand skeletons. Every forecasting window holds one task instance. Each task has
variants (which hand acts, where the objects are, which object moves) that the first frame
shows and the coarse caption does not, so a planner must look at the image to plan.

By concern: `scene` (camera, table, intrinsics), `skeleton` (ARKit hand skeletons posed by a
grip), `tasks` (the task scripts, captions, plans, the plan catalogue), `render` (the video),
`recording` (the HDF5 + MP4 writer, `generate`, the annotations file).
"""

from empire.data.synthetic.recording import ANNOTATIONS_FILE, generate, generate_recording, load_annotations, main
from empire.data.synthetic.scene import EGODEX_INTRINSICS, EGODEX_SIZE, look_at_camera, scaled_intrinsics
from empire.data.synthetic.tasks import TASKS, plan_catalogue, text_corpus

__all__ = ["ANNOTATIONS_FILE", "EGODEX_INTRINSICS", "EGODEX_SIZE", "TASKS", "generate", "generate_recording",
           "load_annotations", "look_at_camera", "main", "plan_catalogue", "scaled_intrinsics", "text_corpus"]
