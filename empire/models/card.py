"""A model card (`README.md`) in every planner and actor bundle (docs/CHECKPOINTS.md, "Model cards").

Hugging Face's model-card layout: YAML front matter that the hub and scripts read
(`library_name`, `tags`, the licence, an `empire` block with the facts a user needs to use the
bundle, and `model-index` with the held-out numbers), then prose for a person. Everything in it
is read from the bundle itself (`planner.json` / `actor.json`, `statistics.json`) and from the
training run's `eval.json`, so a card can be rewritten at any time from the folder; the loaders
(`Planner.from_pretrained`, `load_actor`) ignore it, and the bundles' fingerprints do not hash it.
"""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from empire.layout import FPS

CARD = "README.md"
CARD_VERSION = 1
FRAME = "camera frame of the observation (OpenCV axes: x right, y down, z forward)"
HANDS = ["left", "right"]  # hand 0, hand 1 of every (..., 2, ...) axis
JOINTS = "21 per hand, OpenPose order: 0 wrist, 1-4 thumb, 5-8 index, 9-12 middle, 13-16 ring, 17-20 little"
# The weights are fitted to data under non-commercial terms: EgoDex's recordings and MANO-fitted states.
LICENSE = {"license": "other", "license_name": "empire-mano-egodex-noncommercial",
           "license_link": "https://mano.is.tue.mpg.de/license.html"}
LICENSE_NOTE = (
    "The code that trained this bundle is Apache-2.0; the bundle itself is not. Its weights and statistics are "
    "derived from data under non-commercial terms: the hand states it learns are MANO parameters fitted to the "
    "recordings' skeletons (the MANO model's licence, https://mano.is.tue.mpg.de/license.html, grants "
    "non-commercial scientific research use only; treat what is trained on MANO fits as bound by it), and real "
    "training data are EgoDex recordings (Apple, CC BY-NC-ND 4.0). Use it for non-commercial research; check both "
    "licences before sharing it. A bundle trained on the project's synthetic recordings with its generated "
    "MANO-format stand-in (`provenance.source: synthetic`) holds neither, and is a test artefact.")
KINDS = {"planner": ("planner.json", "empire-planner"), "actor": ("actor.json", "empire-actor")}


def bundle_kind(bundle: Path) -> str:
    for kind, (meta, _) in KINDS.items():
        if (Path(bundle) / meta).exists():
            return kind
    raise FileNotFoundError(f"{bundle} is neither a planner nor an actor bundle (no planner.json or actor.json)")


def read_card(bundle: Path | str) -> tuple[dict, str]:
    """(the front matter, the prose) of a bundle's README.md."""
    text = (Path(bundle) / CARD).read_text()
    if not text.startswith("---\n"):
        raise ValueError(f"{Path(bundle) / CARD} has no YAML front matter")
    head, body = text[4:].split("\n---\n", 1)
    return yaml.safe_load(head), body


def write_card(bundle: Path | str, evaluation: dict | None = None) -> Path:
    """Write (or rewrite) `bundle/README.md` from the bundle's own files and, when the training
    run wrote one, its `eval.json` (`evaluation`)."""
    bundle = Path(bundle)
    kind = bundle_kind(bundle)
    meta = json.loads((bundle / KINDS[kind][0]).read_text())
    statistics = json.loads((bundle / "statistics.json").read_text()) if (bundle / "statistics.json").exists() else {}
    front, body = (_planner if kind == "planner" else _actor)(bundle, meta, statistics, evaluation or {})
    text = "---\n" + yaml.safe_dump(front, sort_keys=False, allow_unicode=True, width=1000) + "---\n" + body
    (bundle / CARD).write_text(text)
    return bundle / CARD


# --------------------------------------------------------------------------- shared parts
def _trained_on(meta: dict, statistics: dict) -> dict:
    config = meta.get("config") or {}
    data = config.get("data", {})
    out = {"dataset": meta.get("dataset"), "train_splits": data.get("train_splits"),
           "test_splits": data.get("test_splits"), "windows": statistics.get("windows"),
           "provenance": meta.get("provenance") or {}}
    return {k: v for k, v in out.items() if v not in (None, {}, [])}


def _provenance_lines(trained: dict) -> str:
    lines = []
    if trained.get("dataset"):
        lines.append(f"- Dataset: `{trained['dataset']}`")
    if trained.get("train_splits"):
        lines.append(f"- Training splits: {', '.join(trained['train_splits'])}; held out: "
                     f"{', '.join(trained.get('test_splits') or []) or 'none'}")
    if trained.get("windows"):
        lines.append(f"- Normalisation statistics over {trained['windows']} training windows (`statistics.json`)")
    provenance = trained.get("provenance", {})
    if provenance.get("source"):
        lines.append(f"- Source of the recordings: `{provenance['source']}`")
    for name, label in (("mano", "MANO model"), ("depth_encoder", "Depth encoder")):
        asset = provenance.get(name)
        if asset:
            lines.append(f"- {label}: `{asset.get('path')}` (fingerprint `{asset.get('fingerprint')}`)")
    if not provenance:
        lines.append("- The bundle records no dataset provenance (saved outside the training jobs).")
    return "\n".join(lines)


def _front(kind: str, meta: dict, tags: list[str], facts: dict, results: list[dict], extra: dict) -> dict:
    front = {"library_name": "empire", **LICENSE, "tags": ["empire", "egocentric", "hand-motion-forecasting",
                                                             "two-hands", "mano", "egodex", *tags], **extra,
             "empire": {"card_version": CARD_VERSION, "format": meta.get("format"), "version": meta.get("version"),
                        "kind": kind, "stage": meta.get("stage"), **facts}}
    if results:
        front["model-index"] = [{"name": f"empire-{kind}", "results": results}]
    return front


def _result(task: str, dataset: str, metrics: list[tuple[str, str, float | None]]) -> dict:
    return {"task": {"type": task, "name": task.replace("-", " ")},
            "dataset": {"type": "egodex", "name": dataset},
            "metrics": [{"type": t, "name": n, "value": v} for n, t, v in metrics if v is not None]}


def _held_out_name(trained: dict) -> str:
    return f"held-out windows ({', '.join(trained.get('test_splits') or ['data.test_splits'])})"


# --------------------------------------------------------------------------- the planner
def _planner(bundle: Path, meta: dict, statistics: dict, evaluation: dict) -> tuple[dict, str]:
    cfg = meta.get("planner", {})
    processor = json.loads((bundle / "processor.json").read_text()) if (bundle / "processor.json").exists() else {}
    trained = _trained_on(meta, statistics)
    base = meta.get("base") or cfg.get("pretrained")
    facts = {"inputs": {"image": f"RGB, resized to {processor.get('image_size')} px square",
                        "depth": "depth features of the window (docs/DATA_SCHEMA.md `depth_features`)",
                        "caption": "text", "fov": "(horizontal, vertical) field of view in radians"},
             "prefix": list(cfg.get("prefix") or []), "output": "a manipulation plan, <cot>...</cot>",
             "max_plan_tokens": processor.get("max_plan_tokens", cfg.get("max_plan_tokens")),
             "caption_template": cfg.get("caption_template"), "base": base, "trained_on": trained}
    results, scores = [], evaluation.get("planner")
    if scores:
        facts["eval"] = {"planner": scores, "chance": evaluation.get("chance", {})}
        results.append(_result("plan-prediction", _held_out_name(trained),
                                [(f"planner {m}", m, v) for m, v in scores.items() if m != "windows"]
                                + [(f"chance {m}", m, v) for m, v in evaluation.get("chance", {}).items()
                                   if m != "windows"]))
    extra = {"pipeline_tag": "image-text-to-text"}
    if base and "/" in base and not Path(base).exists() and not base.startswith(("/", ".")):
        extra["base_model"] = base  # a hub id (a local base folder is not one)
    trained_with_actor = meta.get("trained_with") == "actor"
    heading = "trained with the actor in Stage II" if trained_with_actor else 'Stage I, "Learn to Plan"'
    body = f"""
# EMPIRE planner ({heading})

The planner of EMPIRE's plan-then-act model for egocentric two-hand motion forecasting: a
PaliGemma-2 vision-language model that reads a prefix of the current egocentric image and, as this
bundle's `prefix` says, its depth features, the task caption and the camera's field of view, and
writes a manipulation plan (numbered steps in one `<cot>...</cot>` tag). The hidden states of the plan's tokens (H_plan) condition the Stage II actor,
which turns them into 5 s of two-hand motion.

- Prefix: {', '.join(facts['prefix']) or 'image, depth, caption, fov'} (in that order); the prefix attends
  bidirectionally, the plan causally.
- Image: {facts['inputs']['image']}; depth: one token per depth-feature cell, after the image tokens;
  FoV: one token from (horizontal, vertical) in radians, 2 atan(w / 2 f_x) and 2 atan(h / 2 f_y) of the image as given.
- Plans: at most {facts['max_plan_tokens']} generated tokens; caption template `{facts['caption_template']}`.
- Started from: `{base}`.

## Frames, units, handedness
The planner writes text. The `statistics.json` it carries (the dataset's normalisation statistics
for Stage II and serving) describes hand states in the {FRAME}, metres, hand 0 = left, hand 1 = right.

## Use
```python
from empire.models.planner import Planner
planner, processor, statistics = Planner.from_pretrained("{bundle.name}")
```
The folder is also a PaliGemma checkpoint under `vlm/` (transformers' layout). Plan then act:
`empire.inference.PlanThenAct.load(planner, actor, mano_dir)`.

## Training data
{_provenance_lines(trained)}

## Held-out results
{_planner_table(evaluation)}

## Licence
{LICENSE_NOTE}
"""
    return _front("planner", meta, ["paligemma", "vision-language-model", "planner"], facts, results, extra), body


def _planner_table(evaluation: dict) -> str:
    scores = evaluation.get("planner")
    if not scores:
        return "No `eval.json` was written with this bundle (it was saved outside the Stage I job, or nothing was held out)."
    chance = evaluation.get("chance", {})
    rows = "\n".join(f"| {m} | {v:.3f} | {chance.get(m, float('nan')):.3f} |" for m, v in scores.items() if m != "windows")
    return (f"Decoded plans of {scores.get('windows')} held-out windows against the annotated plans (the Stage I job's "
            f"`eval.json`), beside a chance baseline (each window gets a random training plan). "
            f"Measures: {evaluation.get('measures', '')}.\n\n| measure | planner | chance |\n|---|---|---|\n{rows}")


# --------------------------------------------------------------------------- the actor
def _parameters(bundle: Path) -> int | None:
    from safetensors import safe_open

    weights = bundle / "actor.safetensors"
    if not weights.exists():
        return None
    total = 0
    with safe_open(str(weights), "np") as f:
        for name in f.keys():
            n = 1
            for d in f.get_slice(name).get_shape():
                n *= d
            total += n
    return total


# The held-out scores' choices and metrics, in the words of eval.json's `motion` (the evaluation's
# metrics.json layout: the top level is the best-of-K oracle, `deployable` and `sample_mean` beside it).
CHOICES = ("deployable", "best-of-K", "sample mean")
MOTION_METRICS = ("mpjpe_mm", "wrist_mpjpe_mm", "finger_relative_mpjpe_mm", "fde_mm")


def _choice(block: dict, choice: str) -> dict:
    return {"deployable": block.get("deployable", {}), "sample mean": block.get("sample_mean", {})}.get(choice, block)


def _actor(bundle: Path, meta: dict, statistics: dict, evaluation: dict) -> tuple[dict, str]:
    cfg, config = meta.get("actor", {}), meta.get("config") or {}
    protocol = config.get("eval", {})
    trained = _trained_on(meta, statistics)
    horizon = meta.get("horizon", 60)
    per_hand = meta.get("action_dim", 0) // 2
    sampler = {"euler_steps": cfg.get("euler_steps"), "cfg_scale": cfg.get("cfg_scale"),
               "num_samples": protocol.get("num_samples"),
               "evaluation": {k: protocol.get(k) for k in ("num_samples", "euler_steps", "cfg_scale", "seed")
                              if k in protocol}}
    facts = {"architecture": {"depth": cfg.get("depth"), "width": cfg.get("width"), "heads": cfg.get("heads"),
                              "parameters": _parameters(bundle), "plan_dim": meta.get("plan_dim"),
                              "depth_dim": meta.get("depth_dim", 0)},
             "frame": FRAME, "units": "metres (translations), radians (rotations)", "hands": HANDS,
             "joints": JOINTS, "representation": meta.get("representation"), "per_hand_dim": per_hand,
             "horizon": {"frames": horizon, "fps": FPS, "seconds": horizon / FPS},
             "sampler": sampler, "condition": meta.get("condition_kind", "plan"),
             "planner": meta.get("planner"), "planner_fingerprint": meta.get("planner_fingerprint"),
             "plan_source": meta.get("plan_source"), "planner_training": meta.get("planner_training"),
             "trained_on": trained}
    motion = evaluation.get("motion") or {}
    results = []
    if evaluation:
        facts["eval"] = {"windows": evaluation.get("windows"), "flow_loss": evaluation.get("flow_loss", {}),
                         **({"motion": {kind: motion[kind] for kind in ("plan", "null_condition") if kind in motion},
                             **{k: motion.get(k) for k in ("k", "euler_steps", "cfg_scale", "seed")}}
                            if motion else {})}
        plan = motion.get("plan", {})  # metrics.json's layout (docs/EVALUATION.md): top level = best-of-K
        metrics = [(f"{choice} {m} (mm)", m, _choice(plan, choice).get(m))
                   for choice in CHOICES for m in MOTION_METRICS]
        metrics += [(f"held-out flow loss ({k})", "flow_loss", v) for k, v in evaluation.get("flow_loss", {}).items()]
        results.append(_result("hand-motion-forecasting", _held_out_name(trained), metrics))
    condition = {"prefix": "the planner's prefix hidden states (the caption-only baseline: no plan is decoded)"}.get(
        facts["condition"], f"the hidden states of the plan the planner writes (H_plan; trained on "
                            f"{meta.get('plan_source') or 'predicted'} plans, planner {meta.get('planner_training') or 'frozen'})")
    body = f"""
# EMPIRE actor (Stage II, "Learn to Act")

The actor of EMPIRE's plan-then-act model: a flow-matching diffusion transformer (DiT, {cfg.get('depth')}
layers, width {cfg.get('width')}, {cfg.get('heads')} heads, {_count(facts['architecture']['parameters'])} parameters)
that samples the next {horizon / FPS:g} s of both hands ({horizon} frames at {FPS} fps) from the
current two-hand state and {condition}. It was trained against planner `{meta.get('planner')}`
(fingerprint `{meta.get('planner_fingerprint')}`): serve and evaluate it with that planner.

## Frames, units, handedness, representation
- Frame: the {FRAME}. Translations in metres, rotations in radians.
- Hands: axis 2 of every array, hand 0 = **left**, hand 1 = **right**.
- Representation `{meta.get('representation')}` ({per_hand} numbers per hand and frame; empire/hands/representation.py),
  normalised with the bundle's `statistics.json` ((x - mean) / std); states become joints through MANO
  ({JOINTS}).

## Sampler defaults
- {sampler['euler_steps']} Euler steps from noise (t = 1) to data (t = 0), classifier-free guidance {sampler['cfg_scale']}
  (`actor.euler_steps`, `actor.cfg_scale`).
- The evaluation protocol it was trained with: K = {sampler['num_samples']} samples per window,
  {protocol.get('euler_steps')} steps, guidance {protocol.get('cfg_scale')}; the deployable forecast is the medoid of the K.

## Use
```python
from empire.models.actor import load_actor
actor, normaliser = load_actor("{bundle.name}")
# plan then act: empire.inference.PlanThenAct.load(planner_bundle, actor_bundle, mano_dir)
```

## Training data
{_provenance_lines(trained)}

## Held-out results
{_actor_table(evaluation)}

## Licence
{LICENSE_NOTE}
"""
    tags = ["flow-matching", "diffusion-transformer", "actor", "robotics"]
    return _front("actor", meta, tags, facts, results, {"pipeline_tag": "robotics"}), body


def _count(n: int | None) -> str:
    if n is None:
        return "?"
    return f"{n / 1e6:.1f}M" if n >= 1e6 else f"{n / 1e3:.1f}k"


def _actor_table(evaluation: dict) -> str:
    if not evaluation:
        return "No `eval.json` was written with this bundle (it was saved outside the Stage II job, or nothing was held out)."
    loss = evaluation.get("flow_loss", {})
    text = (f"From the Stage II job's `eval.json`, {evaluation.get('windows')} held-out windows. Flow loss: "
            + ", ".join(f"{k} {v:.4f}" for k, v in loss.items()) + ".")
    motion = evaluation.get("motion")
    if not motion:
        return text + " No MPJPE (the job ran without a MANO folder)."
    rows = []
    for kind, label in (("plan", "with the plan"), ("null_condition", "null condition")):
        block = motion.get(kind)
        if not block:
            continue
        for choice in CHOICES:
            m = _choice(block, choice)
            rows.append(f"| {label} | {choice} | "
                        + " | ".join("-" if m.get(k) is None else f"{m[k]:.1f}" for k in MOTION_METRICS) + " |")
    still = motion.get("plan", {}).get("constant_pose", {})
    if still:  # one trajectory: every choice is the same
        rows.append("| constant pose | - | " + " | ".join("-" if still.get(k) is None else f"{still[k]:.1f}"
                                                          for k in MOTION_METRICS) + " |")
    return (text + f"\n\nMPJPE (mm) with K = {motion.get('k')} samples, {motion.get('euler_steps')} Euler steps, guidance "
            f"{motion.get('cfg_scale')}: deployable = the medoid of the K (no ground truth), best-of-K = the sample "
            f"closest to the ground truth (an oracle), sample mean = the mean over the K.\n\n"
            "| condition | choice | MPJPE | wrist | finger-relative | FDE |\n|---|---|---|---|---|---|\n" + "\n".join(rows))
