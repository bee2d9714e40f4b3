"""The Stage II actor: paper-scale size, causality, plan masking, and that flow matching learns
plan-conditioned trajectories that its 4-step Euler sampler reproduces."""

import numpy as np
import pytest
import torch

from conftest import REPO
from empire.config import load_config
from empire.models.actor import HORIZON, Actor, actor_parameters

ACTION_DIM = 102  # the absolute representation: 2 hands x 51


@pytest.mark.parametrize("row, expected", [("table6_dit_b", 182e6), ("table6_dit_m", 46e6), ("table6_dit_l", 637e6)])
def test_dit_sizes_match_the_paper_on_meta(row, expected):
    """Table 6's rows (configs/paper/): DiT-B (the paper preset) 182M, DiT-M 46M, DiT-L 637M."""
    cfg = load_config(str(REPO / "configs" / "paper" / f"{row}.yaml"))
    if row == "table6_dit_b":
        assert cfg.actor == load_config("paper").actor
    with torch.device("meta"):
        actor = Actor(cfg.actor, plan_dim=cfg.planner.text_hidden_size)
    assert abs(actor_parameters(actor) - expected) / expected < 0.01, actor_parameters(actor)


def _actor(seed=0, plan_dim=16):
    torch.manual_seed(seed)
    actor = Actor(load_config("tiny").actor, plan_dim=plan_dim)
    with torch.no_grad():  # leave adaLN-Zero's identity start: every path must carry signal
        for p in actor.parameters():
            if (p == 0).all():
                p.normal_(0, 0.05)
    return actor.eval()


def _inputs(b=3, length=5, plan_dim=16):
    torch.manual_seed(1)
    return (torch.randn(b, HORIZON, ACTION_DIM), torch.ones(b, HORIZON, ACTION_DIM), torch.rand(b),
            torch.randn(b, ACTION_DIM), torch.ones(b, ACTION_DIM), torch.randn(b, length, plan_dim),
            torch.ones(b, length, dtype=torch.bool))


def test_a_frame_sees_the_state_and_earlier_frames_only():
    actor = _actor()
    noisy, mask, tau, state, state_mask, hidden, plan_mask = _inputs()
    plan, padding = actor.condition(hidden, plan_mask)
    before = actor(noisy, mask, tau, state, state_mask, plan, padding)
    changed = noisy.clone()
    changed[:, 30] += 1.0
    after = actor(changed, mask, tau, state, state_mask, plan, padding)
    assert torch.allclose(before[:, :30], after[:, :30], atol=1e-6)
    assert not torch.allclose(before[:, 30:], after[:, 30:], atol=1e-3)
    other_state = actor(noisy, mask, tau, state + 1.0, state_mask, plan, padding)
    assert not torch.allclose(before[:, 0], other_state[:, 0], atol=1e-3)


def test_padding_and_dropped_plans():
    actor = _actor()
    noisy, mask, tau, state, state_mask, hidden, plan_mask = _inputs()
    plan, padding = actor.condition(hidden, plan_mask)
    reference = actor(noisy, mask, tau, state, state_mask, plan, padding)
    # Padded plan tokens (any content) change nothing.
    longer = torch.cat([hidden, torch.randn(3, 4, 16) * 100], 1)
    longer_mask = torch.cat([plan_mask, torch.zeros(3, 4, dtype=torch.bool)], 1)
    plan2, padding2 = actor.condition(longer, longer_mask)
    assert torch.allclose(actor(noisy, mask, tau, state, state_mask, plan2, padding2), reference, atol=1e-5)
    # A dropped condition is the learned null token whatever the plan, and differs from the plan's.
    drop = torch.ones(3, dtype=torch.bool)
    nulls = [actor(noisy, mask, tau, state, state_mask, *actor.condition(h, plan_mask, drop))
             for h in (hidden, hidden * 3)]
    assert torch.allclose(nulls[0], nulls[1], atol=1e-6) and not torch.allclose(nulls[0], reference, atol=1e-3)
    # A window without any plan token gets the null condition too.
    empty = actor(noisy, mask, tau, state, state_mask, *actor.condition(hidden, torch.zeros_like(plan_mask)))
    assert torch.allclose(empty, nulls[0], atol=1e-6)


@pytest.mark.slow  # trains the tiny actor for a few hundred steps
def test_flow_matching_learns_plan_conditioned_motion():
    """Two plans, two target trajectories from the same state: after training, 4-step Euler
    samples follow the trajectory of the plan they are given (a short, narrow actor for speed)."""
    torch.manual_seed(0)
    horizon, dim = 12, 6
    actor = Actor(load_config("tiny").actor, plan_dim=16, horizon=horizon, action_dim=dim)
    t = torch.linspace(0, 1, horizon)[:, None]
    targets = torch.stack([torch.sin(3 * t + torch.arange(dim)), -torch.cos(2 * t + torch.arange(dim) * 0.5)])
    plans = torch.randn(2, 6, 16)
    state = torch.zeros(2, dim)
    mask, plan_mask = torch.ones_like(targets), torch.ones(2, 6, dtype=torch.bool)
    optimiser = torch.optim.AdamW(actor.parameters(), lr=3e-3)
    generator = torch.Generator().manual_seed(0)
    actor.train()
    losses = []
    for _ in range(STEPS):
        rows = torch.randint(0, 2, (32,), generator=generator)
        loss = actor.loss(targets[rows], mask[rows], state[rows], torch.ones_like(state[rows]), plans[rows], plan_mask[rows],
                          drop=torch.zeros(32, dtype=torch.bool), generator=generator)
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    actor.eval()
    samples = actor.sample(state, torch.ones_like(state), plans, plan_mask, num_samples=4, generator=torch.Generator().manual_seed(1))
    assert samples.shape == (2, 4, horizon, dim)
    error = (samples[:, :, None] - targets[None, None]).abs().mean(dim=(-1, -2))  # (plan, sample, target)
    print(f"flow-matching loss {first:.3f} -> {last:.3f}; mean |error| (plan, sample, target) {error}")
    assert last < 0.5 * first, (first, last)
    assert (error[0, :, 0] < error[0, :, 1]).all() and (error[1, :, 1] < error[1, :, 0]).all()
    assert error[0, :, 0].mean() < 0.15 and error[1, :, 1].mean() < 0.15, error
    again = actor.sample(state, torch.ones_like(state), plans, plan_mask, num_samples=4, generator=torch.Generator().manual_seed(1))
    assert torch.equal(samples, again)


STEPS = 400


def test_actor_bundle_round_trip_and_normalisation(tmp_path, annotated_dataset):
    import json

    from empire.models.actor import load_actor, save_actor

    statistics = json.loads((annotated_dataset / "statistics.json").read_text())
    actor = _actor()
    bundle = save_actor(actor, tmp_path / "actor", statistics, config={"stage": "stage2"})
    loaded, normaliser = load_actor(bundle)
    noisy, mask, tau, state, state_mask, hidden, plan_mask = _inputs()
    plan, padding = actor.condition(hidden, plan_mask)
    assert torch.equal(loaded(noisy, mask, tau, state, state_mask, *loaded.condition(hidden, plan_mask)),
                       actor(noisy, mask, tau, state, state_mask, plan, padding))
    # Normalised actions of the training windows have zero mean and unit spread where valid.
    from empire.data.schema import load_windows

    rows = list(load_windows(annotated_dataset, split="part1", columns=["states", "valid"]))
    actions = torch.tensor(np.stack([r["states"][1:] for r in rows]))  # (N, 60, 2, 51)
    valid = np.stack([r["valid"][1:] for r in rows])
    z = normaliser.normalise(actions, "action").reshape(-1, 2, 51)[torch.from_numpy(valid.reshape(-1, 2))[:, 1]][:, 1]
    varying = torch.tensor(statistics["action"]["std"])[1] > 1e-5  # constant dimensions stay at 0
    assert z.mean(0).abs().max() < 1e-3 and (z.std(0, unbiased=False)[varying] - 1).abs().max() < 1e-2
    assert varying.sum() >= 30  # the synthetic hands keep some twist axes fixed
    assert torch.allclose(normaliser.denormalise(normaliser.normalise(actions, "action")), actions, atol=1e-5)
    with pytest.raises(FileNotFoundError, match="no actor.json"):
        load_actor(tmp_path)


def test_an_untracked_hand_is_unknown_not_a_pose_at_the_origin():
    """The state token sees [s_0 * mask, mask]: a hand whose mask is 0 has no influence through
    its numbers, and differs from a tracked hand at the zero pose (the camera origin)."""
    actor = _actor()
    noisy, mask, tau, state, state_mask, hidden, plan_mask = _inputs()
    plan, padding = actor.condition(hidden, plan_mask)
    untracked = state_mask.clone()
    untracked[:, :51] = 0.0  # the left hand was not tracked at the observation
    reference = actor(noisy, mask, tau, state, untracked, plan, padding)
    other = state.clone()
    other[:, :51] = torch.randn(3, 51) * 10
    assert torch.allclose(actor(noisy, mask, tau, other, untracked, plan, padding), reference, atol=1e-6)
    at_origin = state.clone()
    at_origin[:, :51] = 0.0
    assert not torch.allclose(actor(noisy, mask, tau, at_origin, state_mask, plan, padding), reference, atol=1e-3)


def test_per_component_loss_weighs_a_wrist_number_7_5_times_a_finger_number():
    from empire.models import flow_matching

    actor = _actor()
    components = actor.loss_components()  # left wrist, left fingers, right wrist, right fingers
    assert [(c.start, c.stop) for c in components] == [(0, 6), (6, 51), (51, 57), (57, 102)]
    target, mask = torch.zeros(2, HORIZON, ACTION_DIM), torch.ones(2, HORIZON, ACTION_DIM)
    wrist, finger = target.clone(), target.clone()
    wrist[0, 0, 3] = 1.0  # one wrist-rotation number off by 1
    finger[0, 0, 20] = 1.0  # one finger number off by 1
    ratio = flow_matching.masked_loss(wrist, target, mask, components) / flow_matching.masked_loss(
        finger, target, mask, components)
    assert abs(float(ratio) - 7.5) < 1e-5
    flat = flow_matching.masked_loss(wrist, target, mask) / flow_matching.masked_loss(finger, target, mask)
    assert abs(float(flat) - 1.0) < 1e-6
    # A hand absent from every frame takes no weight: the loss is the other hand's alone.
    one_hand = mask.clone()
    one_hand[..., :51] = 0
    assert torch.allclose(flow_matching.masked_loss(wrist + finger, target, one_hand, components), torch.tensor(0.0))


def test_repeated_draws_share_one_plan_encoding():
    actor = _actor().train()
    noisy, mask, tau, state, state_mask, hidden, plan_mask = _inputs()
    calls = []
    actor.plan_proj.register_forward_hook(lambda module, inputs, output: calls.append(inputs[0].shape[0]))
    rows = []
    actor.action_in.register_forward_hook(lambda module, inputs, output: rows.append(inputs[0].shape[0]))
    loss = actor.loss(noisy, mask, state, state_mask, hidden, plan_mask, repeats=8, weighting="component")
    assert calls == [3] and rows == [24] and torch.isfinite(loss)  # G_psi once per window, 8 draws each
    loss.backward()
    assert actor.plan_proj[0].weight.grad is not None


def test_guidance_runs_both_branches_in_one_call_and_combines_them():
    actor = _actor()
    _, _, _, state, state_mask, hidden, plan_mask = _inputs()
    calls = []
    actor.action_in.register_forward_hook(lambda module, inputs, output: calls.append(inputs[0].shape[0]))
    s, steps, k = 3.0, 2, 2
    guided = actor.sample(state, state_mask, hidden, plan_mask, num_samples=k, steps=steps, cfg_scale=s,
                          generator=torch.Generator().manual_seed(5))
    assert calls == [2 * 3 * k] * steps  # conditional and null rows together, once per step
    # The same integration written out: V = V_null + s (V_cond - V_null).
    plan, padding = actor.condition(hidden, plan_mask)
    plan, padding = plan.repeat_interleave(k, 0), padding.repeat_interleave(k, 0)
    rep = lambda x: x.repeat_interleave(k, 0)  # noqa: E731
    x = torch.randn(3 * k, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(5))
    ones = torch.ones_like(x)
    with torch.no_grad():
        for i in range(steps):
            t = torch.full((3 * k,), i / steps)
            v_cond = actor(x, ones, t, rep(state), rep(state_mask), plan, padding)
            v_null = actor(x, ones, t, rep(state), rep(state_mask), plan, actor.null_padding(padding))
            x = x + (v_null + s * (v_cond - v_null)) / steps
    assert torch.allclose(guided.reshape(3 * k, HORIZON, ACTION_DIM), x, atol=1e-5)
    plain = actor.sample(state, state_mask, hidden, plan_mask, num_samples=k, steps=steps, cfg_scale=0.0,
                         generator=torch.Generator().manual_seed(5))
    assert not torch.allclose(plain, guided, atol=1e-4)


@pytest.mark.parametrize("name", ["absolute", "delta_euler"])
def test_the_actor_receives_the_same_tensors_in_training_and_at_inference(tmp_path, annotated_dataset, name,
                                                                          monkeypatch):
    """No train/serve skew: the same windows through Stage II's training batch (no mirror, no
    state masking) and through the inference path (empire.inference.Acting, which the evaluation
    and Serve run) give the actor equal tensors: state, state mask, condition and its validity,
    depth. Windows with a hand untracked at the observation are among them."""
    from empire.data.schema import load_windows
    from empire.hands.representation import representation
    from empire.inference import Acting
    from empire.models.actor import Normaliser
    from empire.train.engine import WorkerContext
    from empire.train.stage2 import Stage2Task

    cfg = load_config("tiny", [f"actor.representation={name}", "actor.depth_cross_attention=true",
                               "stage2.state_mask_prob=0"])
    rows = list(load_windows(annotated_dataset, split="part1"))[:6]
    rows[1]["valid"][0, 0] = False  # the left hand untracked at the observation
    generator = torch.Generator().manual_seed(0)
    plan_dim = 16
    hidden = [torch.randn(3 + i, plan_dim, generator=generator) for i in range(len(rows))]
    for row, h in zip(rows, hidden):  # as the plan cache hands them to Stage II
        row["hidden"], row["hidden_dim"] = h.numpy().reshape(-1), plan_dim
    states = np.stack([r["states"] for r in rows])
    valid = np.stack([r["valid"] for r in rows])
    statistics = representation(name).statistics([(states, valid)])
    task = Stage2Task(cfg, tmp_path, "", None, statistics, True, [], None, plan_dim)
    task.build(WorkerContext(rank=0, world=1, local_rank=0, device=torch.device("cpu"), dtype=None))
    trained = task.batch(rows, train=True)  # the training batch, without the mirror and state masking
    assert cfg.stage2.flip_prob == 0 and cfg.stage2.state_mask_prob == 0
    held_out = task.batch(rows, train=False)

    actor = task.new_actor().eval()
    acting = Acting(actor, Normaliser(statistics), hands=None, device=torch.device("cpu"))
    seen = {}

    def sample(z_state, state_mask, plan, plan_mask, **options):  # Actor.sample's own `mask` is the action mask
        seen.update(state=z_state, state_mask=state_mask, plan_hidden=plan, plan_mask=plan_mask, depth=options["depth"])
        assert options["mask"] is None  # all ones: nothing known of the future (eval.leak_future_mask off)
        return torch.zeros(len(rows), 1, HORIZON, actor.action_dim)

    monkeypatch.setattr(actor, "sample", sample)
    acting.act(rows, [torch.from_numpy(r["hidden"].reshape(-1, plan_dim)) for r in rows], k=1)
    for key in ("state", "state_mask", "plan_hidden", "plan_mask", "depth"):
        torch.testing.assert_close(seen[key], held_out[key], rtol=0, atol=0, msg=key)
    for key in ("state", "state_mask", "actions", "mask", "depth"):
        torch.testing.assert_close(trained[key], held_out[key], rtol=0, atol=0, msg=key)
    assert seen["state_mask"][1, :actor.action_dim // 2].eq(0).all()  # the untracked hand: masked
    assert seen["state_mask"][1, actor.action_dim // 2:].eq(1).all()


def test_stage2_gives_biases_and_1d_weights_no_weight_decay(tmp_path):
    """The public code's parameter groups in Stage II too (stage2.no_decay_1d)."""
    from empire.hands.representation import representation
    from empire.train.engine import WorkerContext
    from empire.train.stage2 import Stage2Task

    cfg = load_config("tiny")
    assert cfg.stage2.no_decay_1d
    statistics = representation("absolute").statistics([(np.zeros((1, 61, 2, 51)), np.ones((1, 61, 2), bool))])
    task = Stage2Task(cfg, tmp_path, "", None, statistics, True, [], None, 16)
    model, groups = task.build(WorkerContext(rank=0, world=1, local_rank=0, device=torch.device("cpu"), dtype=None))
    decayed = {id(p) for g in groups if g["weight_decay"] for p in g["params"]}
    assert all(g["weight_decay"] in (0.0, cfg.train.weight_decay) for g in groups)
    for name, p in model.named_parameters():
        assert (id(p) in decayed) == (p.ndim >= 2 and not name.endswith(".bias")), name


def test_the_future_mask_reaches_the_actor_only_under_the_leak_switch(monkeypatch):
    """eval.leak_future_mask, off by default: the actor's action mask is all ones (nothing known
    of the future), or, switched on, the rows' ground-truth future validity, exactly training's
    target mask (the public evaluation's leak). The samples then depend on it where a hand is
    lost; a row without its future is refused."""
    from empire.hands.representation import representation
    from empire.inference import Acting
    from empire.models.actor import Normaliser
    from empire.models.actor_processor import ActorProcessor

    cfg = load_config("tiny")
    assert cfg.eval.leak_future_mask is False
    rng = np.random.default_rng(0)
    states = rng.normal(size=(3, 61, 2, 51)) * 0.1
    valid = np.ones((3, 61, 2), bool)
    valid[1, 30:, 0] = False  # window 1's left hand is lost after 2.5 s
    statistics = representation("absolute").statistics([(states, valid)])
    torch.manual_seed(0)
    actor = Actor(cfg.actor, plan_dim=16).eval()
    with torch.no_grad():  # the output layer starts at zero: samples must depend on the inputs
        actor.out.weight.normal_(0, 0.02)
    acting = Acting(actor, Normaliser(statistics), hands=None, device=torch.device("cpu"))
    rows = [{"states": states[i], "valid": valid[i]} for i in range(3)]
    hidden = [torch.randn(4, 16, generator=torch.Generator().manual_seed(i)) for i in range(3)]
    seen, original = {}, actor.sample

    def sample(*args, **options):
        seen["mask"] = options["mask"]
        return original(*args, **options)

    monkeypatch.setattr(actor, "sample", sample)
    off = acting.act(rows, hidden, k=2, seeds=[0, 1, 2])
    assert seen["mask"] is None  # all ones inside Actor.sample
    on = acting.act(rows, hidden, k=2, seeds=[0, 1, 2], leak_future_mask=True)
    _, target_mask = ActorProcessor("absolute", Normaliser(statistics)).actions(states, valid)
    torch.testing.assert_close(seen["mask"], target_mask, rtol=0, atol=0)
    torch.testing.assert_close(on[[0, 2]], off[[0, 2]], rtol=0, atol=0)  # every frame tracked: no difference
    assert not torch.allclose(on[1], off[1])  # a hand lost: the leaked mask changes the samples
    with pytest.raises(ValueError, match="eval.leak_future_mask needs each row's ground-truth validity"):
        acting.act([{"state": states[0, 0], "state_valid": valid[0, 0]}], hidden[:1], k=1, leak_future_mask=True)
