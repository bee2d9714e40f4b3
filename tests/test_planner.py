"""The Stage I planner: prefix layout, plan-only loss, one-pass plan hidden states, the
checkpoint bundle, the paper-scale build, and learning plans from synthetic windows."""

import numpy as np
import pytest
import torch

from empire.config import load_config
from empire.data.schema import load_windows
from empire.data.synthetic import load_annotations, plan_catalogue
from empire.eval.plans import chance_plans, plan_scores
from empire.models.planner import Planner, parameter_counts
from empire.models.processor import INSTRUCTION_TEMPLATES, PlannerProcessor, caption_templates
from empire.models.prefix import plan_loss


@pytest.fixture(scope="module")
def windows(built_dataset, synthetic_root):
    """The session's synthetic windows with their ground-truth captions and plans."""
    truth = load_annotations(synthetic_root)
    rows = list(load_windows(built_dataset))
    for r in rows:
        r["caption"], r["plan"] = truth[r["window_id"]]["caption"], truth[r["window_id"]]["plan"]
    return rows


@pytest.fixture
def planner(tiny_base, tiny_config):
    torch.manual_seed(0)
    model, processor = Planner.from_base(str(tiny_base), tiny_config.planner)
    return model.eval(), processor


def test_prefix_layout_and_loss_only_on_plan_tokens(planner, windows):
    model, processor = planner
    rows = windows[:3]
    batch = processor(rows)
    prefixes = model.prefixes(batch)
    cfg = model.cfg
    for prefix, n_caption in zip(prefixes, batch["caption_lengths"]):
        # [rgb (16); depth (16); <bos> caption "\n"; fov (1)], in that order
        assert prefix.shape[0] == cfg.num_image_tokens + cfg.depth_grid ** 2 + int(n_caption) + 1
    # The caption tokens sit where eq. 1 puts them: after rgb and depth, before the FoV token.
    start = cfg.num_image_tokens + cfg.depth_grid ** 2
    n = int(batch["caption_lengths"][0])
    torch.testing.assert_close(prefixes[0][start:start + n], model.embed(batch["caption_ids"][:1, :n])[0])
    torch.testing.assert_close(prefixes[0][-1], model.fov_encoder(batch["fov"][:1])[0, 0])

    # The batched loss equals the per-row loss computed by hand from an unpadded sequence.
    loss = model(**batch)
    nll, count = 0.0, 0
    for i in range(len(rows)):
        one = {k: v[i:i + 1] for k, v in batch.items()}
        plan = one["plan_ids"][:, : int(one["plan_lengths"][0])]
        prefix = model.prefixes(one)[0]
        embeds = torch.cat([prefix, model.embed(plan)[0]])[None]
        L, P = embeds.shape[1], prefix.shape[0]
        mask = torch.ones(1, 1, L, L, dtype=torch.bool).tril()
        mask[..., :P] = True  # the prefix is visible to every query (prefix-LM)
        hidden = model.run_decoder(embeds, mask, torch.arange(L)[None])
        ids = torch.cat([torch.zeros(1, P, dtype=torch.long), plan], 1)
        plan_mask = torch.arange(L)[None] >= P
        nll += float(plan_loss(model.logits(hidden), ids, plan_mask).detach()) * plan.shape[1]
        count += plan.shape[1]
    assert float(loss) == pytest.approx(nll / count, rel=1e-5)

    # Gradients reach the trained parts only.
    loss.backward()
    assert model.vlm.model.vision_tower.embeddings.patch_embedding.weight.grad is None  # SigLIP frozen
    assert model.depth_mapper.mlp[0].weight.grad.abs().sum() > 0
    assert model.fov_encoder.mlp[0].weight.grad.abs().sum() > 0
    assert model.vlm.model.multi_modal_projector.linear.weight.grad.abs().sum() > 0


def test_activation_checkpointing_gives_the_same_loss_and_gradients(planner, windows):
    """What the GPU runs use (train.activation_checkpointing): recomputation, not a new model."""
    model, processor = planner
    batch = processor(windows[:2])
    model.train()
    loss = model(**batch)
    loss.backward()
    reference = [p.grad.clone() for p in model.parameters() if p.requires_grad]
    model.zero_grad()
    model.enable_activation_checkpointing()
    checkpointed = model(**batch)
    checkpointed.backward()
    torch.testing.assert_close(checkpointed, loss)
    for a, b in zip(reference, [p.grad for p in model.parameters() if p.requires_grad]):
        torch.testing.assert_close(a, b)


def test_one_pass_plan_hidden_states_equal_the_re_encode(planner, windows):
    model, processor = planner
    rows = windows[:4]
    batch = processor(rows, with_plans=False)
    out = model.generate(batch, processor, max_new_tokens=24)
    assert all(len(t) == 24 for t in out.token_ids)  # random weights never close the plan
    assert [h.shape for h in out.hidden] == [(24, model.vlm.config.text_config.hidden_size)] * 4
    reencoded = model.encode_plan(batch, out.token_ids)  # the public code's second pass
    for one, two in zip(out.hidden, reencoded):
        torch.testing.assert_close(one, two, rtol=1e-4, atol=1e-5)
    # Batched with others (left padding) or alone: the same plan and states.
    alone = model.generate({k: v[1:2] for k, v in batch.items()}, processor, max_new_tokens=24)
    assert torch.equal(alone.token_ids[0], out.token_ids[1])
    torch.testing.assert_close(alone.hidden[0], out.hidden[1], rtol=1e-4, atol=1e-5)
    # Without the KV cache (recomputing everything each step): the same tokens.
    slow = model.generate(batch, processor, max_new_tokens=24, use_cache=False)
    assert all(torch.equal(a, b) for a, b in zip(slow.token_ids, out.token_ids))


def _forced(model, tokens):
    """The decoder made to emit `tokens` in order (then the last one again), whatever it sees."""
    seen, original = [], model.logits

    def forced(hidden):
        logits = original(hidden) * 0
        logits[..., tokens[min(len(seen), len(tokens) - 1)]] = 1.0
        seen.append(1)
        return logits

    model.softcap = None
    model.logits = forced


def test_generation_stops_at_the_closing_delimiter(planner, windows):
    model, processor = planner
    batch = processor(windows[:1], with_plans=False)
    close = processor.tokenizer.encode("</cot>", add_special_tokens=False)
    _forced(model, close)  # the decoder's choice made deterministic: "</cot>"'s tokens in order
    out = model.generate(batch, processor, max_new_tokens=40)
    assert out.closed == [True] and out.text[0].endswith("</cot>")
    assert len(out.token_ids[0]) == len(close) == out.hidden[0].shape[0]


def test_span_eos_ends_the_ids_and_the_span_with_eos_as_the_re_encode_does(planner, tiny_config):
    """planner.span_eos (the public code's H_plan): a plan that closes takes EOS as one more
    input, so its ids and its span end with EOS, and the one-pass states equal the re-encode's;
    a plan whose next token is EOS is that one EOS. Without it, EOS is in neither."""
    import dataclasses

    model, processor = planner
    eos = processor.tokenizer.eos_token_id
    close = processor.tokenizer.encode("</cot>", add_special_tokens=False)
    rng = np.random.default_rng(0)  # two windows of noise: the decoder is forced below
    tokens = tiny_config.planner.depth_grid ** 2
    rows = [{"image_jpeg": rng.integers(0, 255, (72, 128, 3), dtype=np.uint8), "fov": np.array([1.2, 0.8]),
             "depth_features": rng.normal(size=(tokens, tiny_config.planner.depth_feature_dim)), "caption": c}
            for c in ("Open the box.", "Stack the cubes.")]
    batch = processor(rows, with_plans=False)
    model.cfg = dataclasses.replace(model.cfg, span_eos=True)
    _forced(model, close)
    out = model.generate(batch, processor, max_new_tokens=40)
    assert out.closed == [True, True] and all(t.endswith("</cot>") for t in out.text)  # EOS is not text
    assert [ids.tolist() for ids in out.token_ids] == [[*close, eos]] * 2
    assert [h.shape[0] for h in out.hidden] == [len(close) + 1] * 2
    for one, two in zip(out.hidden, model.encode_plan(batch, out.token_ids)):
        torch.testing.assert_close(one, two, rtol=1e-4, atol=1e-5)
    _forced(model, [eos])
    out = model.generate(batch, processor, max_new_tokens=40)
    assert [ids.tolist() for ids in out.token_ids] == [[eos]] * 2 and out.closed == [False, False]
    assert [h.shape[0] for h in out.hidden] == [1, 1]
    model.cfg = dataclasses.replace(model.cfg, span_eos=False)
    out = model.generate(batch, processor, max_new_tokens=40)
    assert [len(ids) for ids in out.token_ids] == [0, 0] and [h.shape[0] for h in out.hidden] == [0, 0]


def test_bundle_round_trip_needs_nothing_else(planner, windows, tmp_path):
    model, processor = planner
    stats = {"state": {"mean": [0.0], "std": [1.0]}}
    model.save_pretrained(tmp_path / "planner", processor, stats, {"preset": "tiny"})
    loaded, loaded_processor, loaded_stats = Planner.from_pretrained(tmp_path / "planner")
    assert loaded_stats == stats
    batch = processor(windows[:2])
    assert torch.equal(loaded_processor(windows[:2])["plan_ids"], batch["plan_ids"])
    with torch.no_grad():
        torch.testing.assert_close(loaded(**batch), model(**batch), rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match="not a planner checkpoint"):
        Planner.from_pretrained(tmp_path)


def test_paper_preset_builds_on_meta_with_3b_parameters():
    from empire.standins.tokenizer import build_plan_tokenizer

    cfg = load_config("paper").planner
    tokenizer = build_plan_tokenizer(["a b c"], 300)
    with torch.device("meta"):
        model = Planner.from_config(cfg, tokenizer)
    counts = parameter_counts(model)
    assert 2.9e9 < counts["vlm"] < 3.1e9, counts  # PaliGemma-2-3B
    assert counts["language_model"] == pytest.approx(2.614e9, rel=0.01)  # Gemma-2-2B
    assert counts["vision_tower"] == pytest.approx(0.4128e9, rel=0.01)  # SigLIP-So400m/14
    assert counts["depth_mapper"] == 1024 * 4608 + 4608 + 4608 * 2304 + 2304
    assert counts["trainable"] == counts["total"] - counts["vision_tower"]
    assert model.vlm.config.vision_config.image_size == 224 and cfg.num_image_tokens == 256


def test_tiny_planner_learns_plans_much_better_than_chance(tiny_base, tiny_config, windows):
    """In-process training (the Ray Train job runs the same loss): held-out windows' decoded plans."""
    torch.manual_seed(0)
    model, processor = Planner.from_base(str(tiny_base), tiny_config.planner)
    held_out = windows[::3]
    train = [w for i, w in enumerate(windows) if i % 3]
    optimizer = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3, weight_decay=0.1)
    rng = np.random.default_rng(0)
    model.train()
    for _ in range(150):
        loss = model(**processor([train[i] for i in rng.choice(len(train), 8)]))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        optimizer.step()
    model.eval()
    out = model.generate(processor(held_out, with_plans=False), processor)
    truth = [w["plan"] for w in held_out]
    catalogue = plan_catalogue()
    learned = plan_scores(out.text, truth, catalogue)
    chance = plan_scores(chance_plans([w["plan"] for w in train], len(truth)), truth, catalogue)
    # 5 held-out windows: one window is 0.2 of template accuracy. Fresh-clone runs have landed
    # on 0.6-1.0, against 0.2-0.33 for chance.
    assert learned["template"] >= 0.6 and learned["template"] > chance["template"] + 0.3, (learned, chance)
    assert learned["word_similarity"] > chance["word_similarity"] + 0.15, (learned, chance)
    assert all(out.closed), out.text


def test_plan_targets_are_uncut_and_captions_enter_in_their_template(planner, tmp_path):
    _, processor = planner
    tok = processor.tokenizer
    long_plan = "<cot>" + " ".join(f"{i}. the left hand reaches for the cube and grasps it." for i in range(1, 30)) \
        + "</cot>"
    assert len(tok.encode(long_plan, add_special_tokens=False)) > processor.max_plan_tokens == 96
    ids = processor.plan_ids(long_plan)  # generation's limit is not the target's
    assert len(ids) > 96 and ids[-1] == tok.eos_token_id
    guarded = PlannerProcessor(tok, processor.image_size, 96, max_target_tokens=5)
    ids = guarded.plan_ids(long_plan)
    assert len(ids) == 5 and ids[-1] != tok.eos_token_id  # a cut target never ended

    caption = "Left hand: None. Right hand: Pick up the cube."
    assert processor.caption_ids(caption) == [tok.bos_token_id, *tok.encode(caption + "\n", add_special_tokens=False)]
    templated = PlannerProcessor(tok, processor.image_size, 96, templates=caption_templates("instruction"), seed=3)
    assert templated.caption_text(caption) == INSTRUCTION_TEMPLATES[0].format(caption)  # inference: the first
    # Token for token the public code's prefix: its template, then the "\n" PaliGemma's processor adds.
    assert all(t.endswith("\nResponse:\n\n") for t in INSTRUCTION_TEMPLATES)
    assert templated.caption_text(caption).startswith(f"Below is a task instruction.\nTask: {caption}\n\n")
    assert templated.caption_text(caption).startswith("Below is a task instruction.\nTask: Left hand: None.")
    drawn = [templated.caption_text(caption, randomize=True) for _ in range(200)]
    assert {d.replace(caption, "{}") for d in drawn} == set(INSTRUCTION_TEMPLATES)  # all five, at random
    again = PlannerProcessor(tok, processor.image_size, 96, templates=caption_templates("instruction"), seed=3)
    assert [again.caption_text(caption, randomize=True) for _ in range(200)] == drawn  # seeded
    # The bundle keeps its templates and limits; loading needs nothing else.
    templated.save_pretrained(tmp_path)
    loaded = PlannerProcessor.from_pretrained(tmp_path)
    assert loaded.templates == INSTRUCTION_TEMPLATES and loaded.max_target_tokens == 0
    assert loaded.caption_ids(caption) == templated.caption_ids(caption)
    with pytest.raises(ValueError, match="planner.caption_template"):
        load_config("tiny", ["planner.caption_template=fancy"])


def test_a_tiny_base_is_built_once_per_machine_and_copied_as_built(tmp_path, monkeypatch, tiny_config):
    """save_tiny_paligemma builds a base into its cache once; the next base of the same
    architecture and seed is a copy of that entry, file for file what a build makes. Another seed,
    architecture or corpus is another entry, and a cache that cannot be written only means
    building every time."""
    from dataclasses import replace

    from empire.data.synthetic import text_corpus
    from empire.standins.planner import cached_base, save_tiny_paligemma

    cfg, corpus = tiny_config.planner, text_corpus()
    monkeypatch.setenv("EMPIRE_BASE_CACHE", str(tmp_path / "cache"))
    built = save_tiny_paligemma(tmp_path / "built", cfg)
    entry = cached_base(cfg, 0, corpus)
    assert list((tmp_path / "cache").iterdir()) == [entry] and (entry / "model.safetensors").exists()
    (entry / "from_the_cache").write_text("")  # what a copy has and a build does not
    copied = save_tiny_paligemma(tmp_path / "copied", cfg)
    assert (copied / "from_the_cache").exists() and not (built / "from_the_cache").exists()
    monkeypatch.setenv("EMPIRE_BASE_CACHE", str(tmp_path / "a_file" / "cache"))  # under a file: not writable
    (tmp_path / "a_file").touch()
    rebuilt = save_tiny_paligemma(tmp_path / "rebuilt", cfg)
    names = sorted(p.name for p in built.iterdir())
    assert names == sorted(p.name for p in rebuilt.iterdir()) and "model.safetensors" in names
    for name in names:
        assert (copied / name).read_bytes() == (built / name).read_bytes() == (rebuilt / name).read_bytes(), name
    keys = {cached_base(cfg, 0, corpus).name, cached_base(cfg, 1, corpus).name, cached_base(cfg, 0, corpus[1:]).name,
            cached_base(replace(cfg, vocab_size=cfg.vocab_size + 64), 0, corpus).name}
    assert len(keys) == 4 and entry.name in keys
    # The planner's own fields around the base (a run's dataset names its depth encoder) share it.
    assert cached_base(replace(cfg, depth_encoder="/another/encoder", prefix=("rgb", "caption")), 0, corpus).name == \
        entry.name
    assert not list(tmp_path.rglob("*.tmp"))
