"""Model cards (empire/models/card.py, docs/CHECKPOINTS.md): every saved planner and actor bundle
has a README.md whose YAML front matter states what it is, its frames, units, handedness,
representation, sampler defaults, provenance and the held-out numbers of its training run's
eval.json, and the bundle still loads with `from_pretrained` / `load_actor`."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from empire.config import config_to_dict, load_config
from empire.models.card import CARD, FRAME, read_card, write_card


def _check_license_and_tags(front: dict, kind: str) -> None:
    assert front["library_name"] == "empire"
    assert front["license"] == "other" and front["license_link"].startswith("https://mano.is.tue.mpg.de")
    assert {"empire", "mano", "hand-motion-forecasting", kind} <= set(front["tags"])
    assert front["empire"]["kind"] == kind


def test_a_saved_planner_has_a_card_and_still_loads(tmp_path, tiny_base, tiny_config):
    from empire.models.bundle import planner_fingerprint
    from empire.models.planner import Planner

    planner, processor = Planner.from_base(str(tiny_base), tiny_config.planner)
    provenance = {"source": "synthetic", "mano": {"path": "/models/mano", "fingerprint": "0123456789abcdef"}}
    bundle = planner.save_pretrained(tmp_path / "planner", processor, {"windows": 12}, config_to_dict(tiny_config),
                                     {"stage": "stage1", "base": str(tiny_base), "dataset": "/data/annotated",
                                      "provenance": provenance})
    front, body = read_card(bundle)
    _check_license_and_tags(front, "planner")
    facts = front["empire"]
    assert (facts["format"], facts["version"], facts["stage"]) == ("empire-planner", 1, "stage1")
    assert facts["prefix"] == list(tiny_config.planner.prefix)
    assert facts["max_plan_tokens"] == tiny_config.planner.max_plan_tokens
    assert facts["trained_on"] == {"dataset": "/data/annotated", "train_splits": list(tiny_config.data.train_splits),
                                   "test_splits": list(tiny_config.data.test_splits), "windows": 12,
                                   "provenance": provenance}
    assert "base_model" not in front  # a local folder is not a hub id
    assert "model-index" not in front and "No `eval.json`" in body
    assert "0123456789abcdef" in body and "hand 0 = left" in body
    # A card with held-out numbers (Stage I's eval.json layout) keeps them exactly.
    evaluation = {"planner": {"windows": 2, "exact": 0.5, "word_similarity": 0.8125},
                  "chance": {"windows": 2, "exact": 0.0, "word_similarity": 0.40625}, "measures": "exact match"}
    fingerprint = planner_fingerprint(bundle)
    write_card(bundle, evaluation)
    assert planner_fingerprint(bundle) == fingerprint  # the card is no part of what identifies the weights
    front, body = read_card(bundle)
    assert front["empire"]["eval"] == {"planner": evaluation["planner"], "chance": evaluation["chance"]}
    metrics = {m["name"]: m["value"] for m in front["model-index"][0]["results"][0]["metrics"]}
    assert metrics == {"planner exact": 0.5, "planner word_similarity": 0.8125, "chance exact": 0.0,
                       "chance word_similarity": 0.40625}
    loaded, _, statistics = Planner.from_pretrained(bundle)
    assert statistics == {"windows": 12} and loaded.cfg == planner.cfg


def test_the_stage1_job_writes_the_card_with_its_eval_json(stage1_run):
    """The real Stage I job (its own local Ray): the card's numbers are eval.json's."""
    from empire.models.planner import Planner

    bundle, evaluation = stage1_run / "planner", json.loads((stage1_run / "eval.json").read_text())
    front, body = read_card(bundle)
    assert evaluation["planner"]["windows"] == 2  # STAGE1_ARGS: stage1.final_eval_windows=2
    assert front["empire"]["eval"]["planner"] == evaluation["planner"]
    assert front["empire"]["eval"]["chance"] == evaluation["chance"]
    metrics = {m["name"]: m["value"] for m in front["model-index"][0]["results"][0]["metrics"]}
    for who in ("planner", "chance"):
        for measure, value in evaluation[who].items():
            if measure != "windows":
                assert metrics[f"{who} {measure}"] == value
    assert front["empire"]["trained_on"]["provenance"] == json.loads((bundle / "planner.json").read_text())["provenance"]
    assert front["empire"]["trained_on"]["provenance"]["source"] == "synthetic"
    assert f"{evaluation['planner']['exact']:.3f}" in body
    Planner.from_pretrained(bundle)  # the folder still loads


def test_an_actor_bundle_of_stage2_has_a_card_with_its_eval_json(tmp_path, planner_bundle, annotated_dataset,
                                                                  mano_dir):
    """Stage II's task (the one the job hands to Ray Train) run in this process on CPU: its export
    writes the card, its finish writes eval.json and rewrites the card with its numbers."""
    import types

    from empire.hands.representation import representation
    from empire.models.actor import load_actor
    from empire.models.bundle import planner_fingerprint
    from empire.provenance import dataset_provenance
    from empire.train.engine import WorkerContext
    from empire.data.plan_join import EVAL_COLUMNS, joined_rows, shard_pairs
    from empire.train.stage2 import Stage2Task

    cpu = WorkerContext(rank=0, world=1, local_rank=0, device=torch.device("cpu"), dtype=None)
    cfg = load_config("tiny", ["stage2.plan_source=annotated", "data.test_splits=[part1]", "stage2.final_eval_windows=2",
                               "eval.num_samples=3"])
    held_out = shard_pairs(annotated_dataset, None, ["part1"])
    rows = joined_rows(held_out, EVAL_COLUMNS, False, limit=4)
    statistics = representation(cfg.actor.representation).statistics(
        [(np.stack([r["states"] for r in rows]), np.stack([r["valid"] for r in rows]))])
    plan_dim = json.loads((planner_bundle / "planner.json").read_text())["planner"]["text_hidden_size"]
    out = tmp_path / "stage2"
    task = Stage2Task(cfg, out, str(planner_bundle), planner_fingerprint(planner_bundle), statistics, False, held_out,
                      str(mano_dir), plan_dim, "", dataset_provenance(annotated_dataset))
    module, _ = task.build(cpu)
    task.setup(cpu, None)
    task.export(module, task.bundle_path())
    front, body = read_card(task.bundle_path())
    assert "model-index" not in front and "No `eval.json`" in body
    # finish() reads only the engine's `.module` (DeepSpeed's wrapper of the model).
    with torch.no_grad():
        task.finish(types.SimpleNamespace(module=module.eval()), cpu)
    evaluation = json.loads((out / "eval.json").read_text())
    front, body = read_card(task.bundle_path())
    _check_license_and_tags(front, "actor")
    facts = front["empire"]
    assert facts["frame"] == FRAME and facts["hands"] == ["left", "right"] and "metres" in facts["units"]
    assert facts["representation"] == "absolute" and facts["per_hand_dim"] == 51
    assert facts["horizon"] == {"frames": 60, "fps": 12, "seconds": 5.0}
    assert facts["sampler"]["euler_steps"] == cfg.actor.euler_steps and facts["sampler"]["cfg_scale"] == cfg.actor.cfg_scale
    assert facts["sampler"]["num_samples"] == 3 == evaluation["motion"]["k"]
    assert facts["planner_fingerprint"] == planner_fingerprint(planner_bundle)
    assert facts["trained_on"]["provenance"]["mano"] == dataset_provenance(annotated_dataset)["mano"]
    assert facts["architecture"]["parameters"] == sum(p.numel() for p in module.actor.parameters())
    # The numbers are eval.json's, in the front matter and in the prose.
    assert facts["eval"]["flow_loss"] == evaluation["flow_loss"]
    assert facts["eval"]["motion"]["plan"] == evaluation["motion"]["plan"]  # metrics.json's layout
    metrics = {m["name"]: m["value"] for m in front["model-index"][0]["results"][0]["metrics"]}
    plan = evaluation["motion"]["plan"]
    assert metrics["deployable mpjpe_mm (mm)"] == plan["deployable"]["mpjpe_mm"]
    assert metrics["best-of-K mpjpe_mm (mm)"] == plan["mpjpe_mm"]  # the top level: the oracle
    assert metrics["held-out flow loss (trained)"] == evaluation["flow_loss"]["trained"]
    assert f"| with the plan | deployable | {plan['deployable']['mpjpe_mm']:.1f} |" in body
    assert f"| constant pose | - | {plan['constant_pose']['mpjpe_mm']:.1f} |" in body
    # The folder still loads as before.
    actor, normaliser = load_actor(task.bundle_path())
    assert normaliser.per_hand == 51 and (task.bundle_path() / CARD).exists()


def test_a_card_is_refused_for_a_folder_that_is_no_bundle(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a planner nor an actor bundle"):
        write_card(tmp_path)
