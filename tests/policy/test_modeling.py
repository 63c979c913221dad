"""The generator: both cross-attention readings, k = 0 = plain BC, padding invariance, save/load."""

from dataclasses import replace

import pytest
import torch
from safetensors.torch import load_file, save_file

from raea.policy.modeling_raea import RAEAGenerator, masked_mse
from raea.testing import SyntheticCopyTask, tiny_config


def _batch(cfg, seed=0, B=6):
    return SyntheticCopyTask(cfg, seed=seed).batch(0, B)


@pytest.mark.parametrize("reading", ["standard", "literal"])
@pytest.mark.parametrize("status", ["all", "no_proprio", "no_action_proprio"])
def test_readings_and_ablations_run_and_backprop(reading: str, status: str) -> None:
    cfg = tiny_config(cross_attention=reading, status=status)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg)
    batch = _batch(cfg)
    assert model.predict(batch).shape == (6, cfg.chunk, 9)
    loss, info = model(batch)
    loss.backward()
    assert torch.isfinite(loss) and info["loss"] == pytest.approx(float(loss.detach()))
    grad = (
        model.action_enc.mlp.fc1.weight.grad
        if status != "no_action_proprio"
        else model.ret_obs_proj.proj.weight.grad
    )
    assert grad is not None and grad.abs().sum() > 0


def test_main_branch_modality_switches() -> None:
    for kw in ({"use_instruction": False}, {"use_observation": False}, {"use_proprio": False}):
        cfg = tiny_config(**kw)
        batch = _batch(cfg)
        if not cfg.use_observation:
            del batch["obs_tokens"]
        assert RAEAGenerator(cfg).predict(batch).shape == (6, cfg.chunk, 9)


def test_k0_is_plain_bc_and_ignores_retrieval() -> None:
    cfg = tiny_config(k=0)
    model = RAEAGenerator(cfg).eval()
    names = [n for n, _ in model.named_parameters()]
    assert not any(
        n.startswith(("ret_", "fusion", "action_enc", "state_token", "policy_token")) for n in names
    )
    batch = _batch(cfg)
    out = model.predict(batch)
    stripped = {k: v for k, v in batch.items() if not k.startswith("ret_")}
    assert torch.equal(model.predict(stripped), out)


@pytest.mark.parametrize("reading", ["standard", "literal"])
def test_padding_never_changes_the_loss(reading: str) -> None:
    cfg = tiny_config(cross_attention=reading)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg).eval()
    batch = _batch(cfg)
    batch["ret_step_mask"][:, 1, -1] = False  # an invalid step in slot 1
    batch["action_step_mask"][:, -1] = False  # episode end inside the chunk
    with torch.no_grad():
        ref, _ = model(batch)
    garbage = {k: v.clone() for k, v in batch.items()}
    pad = ~batch["action_mask"]  # (B, 9) padded dims
    garbage["action"][pad[:, None, :].expand_as(garbage["action"])] = float("nan")
    garbage["action"][:, -1] = 1e6  # invalid step
    garbage["proprio"][pad] = 123.0
    rpad = ~batch["ret_action_mask"]  # (B, k, 9)
    garbage["ret_actions"][rpad[:, :, None, :].expand_as(garbage["ret_actions"])] = -77.0
    garbage["ret_proprio"][rpad[:, :, None, :].expand_as(garbage["ret_proprio"])] = float("inf")
    garbage["ret_actions"][:, 1, -1] = 55.0  # the invalid step
    empty = ~batch["ret_valid"]
    for key in ("ret_instr_vec", "ret_obs_vec", "ret_actions", "ret_proprio"):
        garbage[key][empty] = 9.0  # empty slots
    with torch.no_grad():
        got, _ = model(garbage)
    assert torch.isfinite(got)
    assert torch.equal(got, ref)
    garbage["ret_actions"][:, 0, 0, 0] += 1.0  # a valid entry does change it (the test can fail)
    with torch.no_grad():
        assert not torch.equal(model(garbage)[0], ref)


def test_masked_mse_known_answer() -> None:
    pred = torch.zeros(1, 2, 9)
    target = torch.full((1, 2, 9), float("nan"))
    target[0, 0, :2] = torch.tensor([1.0, 3.0])
    dims = torch.zeros(1, 9, dtype=torch.bool)
    dims[0, :2] = True
    steps = torch.tensor([[True, False]])
    loss, n = masked_mse(pred, target, dims, steps)
    assert int(n) == 2 and float(loss) == pytest.approx((1 + 9) / 2)


def test_save_load_identical_outputs(tmp_path) -> None:
    cfg = tiny_config(dropout=0.1)
    torch.manual_seed(3)
    model = RAEAGenerator(cfg).eval()
    save_file(model.state_dict(), str(tmp_path / "model.safetensors"))
    torch.manual_seed(99)
    other = RAEAGenerator(cfg).eval()
    other.load_state_dict(load_file(str(tmp_path / "model.safetensors")))
    batch = _batch(cfg)
    torch.testing.assert_close(other.predict(batch), model.predict(batch), atol=0, rtol=0)


def test_bad_batch_names_the_key() -> None:
    cfg = tiny_config()
    batch = _batch(cfg)
    batch["ret_actions"] = batch["ret_actions"][:, :1]
    with pytest.raises(ValueError, match="ret_actions.*expected"):
        RAEAGenerator(cfg)(batch)
    del batch["action"]
    with pytest.raises(ValueError, match="missing.*'action'"):
        RAEAGenerator(cfg)(batch)


@pytest.mark.parametrize("reading", ["standard", "literal"])
def test_fusion_gate_starts_as_plain_bc_and_opens(reading: str, tmp_path) -> None:
    """Closed at initialisation, retrieval cannot change the output; on the copy task the gate opens."""
    from raea.train.trainer import TrainConfig, Trainer

    cfg = tiny_config(cross_attention=reading, fusion_gate=True, d_model=32, chunk=1, fragment_length=2)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg).eval()
    batch = _batch(cfg)
    shuffled = dict(batch, ret_actions=batch["ret_actions"].flip(0), ret_obs_vec=batch["ret_obs_vec"] + 1)
    assert torch.equal(model.predict(batch), model.predict(shuffled))
    task = SyntheticCopyTask(cfg, action_dims=2)
    tc = TrainConfig(steps=150, batch_size=32, lr=3e-3, progress=False, checkpoint_every=10**6, threads=1)
    Trainer(model.train(), task, tc, tmp_path, tensorboard=False).train()
    model.eval()
    assert float(torch.tanh(model.fusion.gate.detach()).abs().max()) > 0.1, model.fusion.gate
    with torch.no_grad():
        assert float(model(task.batch(10**6, 64))[0]) < 0.2


def test_anchoring_interpolates_with_the_nearest_fragment_by_distance() -> None:
    """REGENT's rule inside the generator: w = exp(-lambda * (1 - cos) / scale) on fragment slot 0."""
    lam, scale = 2.0, 0.5
    cfg = tiny_config(anchor_lambda=lam, anchor_scale=scale)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg).eval()
    plain = RAEAGenerator(replace(cfg, anchor_lambda=0.0)).eval()
    plain.load_state_dict(model.state_dict())
    batch = _batch(cfg)
    nn_obs, nn_act = batch["ret_obs_vec"][:, 0], batch["anchor_actions"][:, : cfg.chunk]
    # sample 0: the query is the fragment's observation (w = 1): the fragment's actions, exactly
    batch["query_obs_vec"][0] = nn_obs[0] * 3.0
    # sample 1: orthogonal (d = 1): w = exp(-lam / scale)
    q = torch.randn(cfg.obs_dim)
    batch["query_obs_vec"][1] = q - (q @ nn_obs[1]) / (nn_obs[1] @ nn_obs[1]) * nn_obs[1]
    # sample 2: no fragment in slot 0: the prediction unchanged
    batch["ret_valid"][2, 0] = False
    # sample 3: the fragment's step 1 invalid: that step unchanged, step 0 anchored
    batch["ret_step_mask"][3, 0, 1] = False
    out, raw = model.predict(batch), plain.predict(batch)
    dims = batch["action_mask"][0]
    assert torch.allclose(out[0][:, dims], nn_act[0][:, dims], atol=1e-5)
    w = torch.exp(torch.tensor(-lam / scale))
    mix = w * nn_act[1] + (1 - w) * raw[1]
    assert torch.allclose(out[1][:, dims], mix[:, dims], atol=1e-5)
    assert torch.equal(out[1][:, ~dims], raw[1][:, ~dims])  # padded dims are never mixed
    assert torch.equal(out[2], raw[2])
    assert torch.equal(out[3, 1], raw[3, 1]) and not torch.equal(out[3, 0], raw[3, 0])
    # the loss is on the mix: it trains
    loss, _ = RAEAGenerator(cfg)(batch)
    loss.backward()
    assert torch.isfinite(loss)


def test_anchoring_needs_its_query_vector_and_retrieval() -> None:
    cfg = tiny_config(anchor_lambda=1.0)
    batch = _batch(cfg)
    del batch["anchor_actions"]
    with pytest.raises(ValueError, match="anchor_actions"):
        RAEAGenerator(cfg).predict(batch)
    from raea.errors import UserError

    with pytest.raises(UserError, match="k=0"):
        tiny_config(k=0, anchor_lambda=1.0)
    for bad in (-1.0, float("nan"), 1e4):
        with pytest.raises(UserError, match="anchor_lambda"):
            tiny_config(anchor_lambda=bad)
    with pytest.raises(UserError, match="anchor_scale"):
        tiny_config(anchor_lambda=1.0, anchor_scale=0.0)


def test_status_fragments_name_no_task_and_relative_ones_only_the_difference() -> None:
    """``fragment_tokens``: "status" never reads a fragment's instruction or observation vector;
    "relative" reads only the fragment's observation minus the query's."""
    torch.manual_seed(0)
    blind = tiny_config(fragment_tokens="status", use_observation=False, use_instruction=False)
    model = RAEAGenerator(blind).eval()
    assert not any(n.startswith(("ret_instr_proj", "ret_obs_proj")) for n, _ in model.named_parameters())
    batch = _batch(blind)
    out = model.predict(batch)
    other = dict(batch, ret_instr_vec=torch.randn_like(batch["ret_instr_vec"]))
    other["ret_obs_vec"] = torch.randn_like(batch["ret_obs_vec"])
    assert torch.equal(model.predict(other), out)
    moved = dict(batch, ret_actions=batch["ret_actions"].flip(0))
    assert not torch.allclose(model.predict(moved), out)  # the fragments' actions are read

    rel = tiny_config(fragment_tokens="relative", use_observation=False)
    model = RAEAGenerator(rel).eval()
    batch = _batch(rel)
    out = model.predict(batch)
    shift = torch.randn(rel.obs_dim)
    same = dict(batch, query_obs_vec=batch["query_obs_vec"] + shift, ret_obs_vec=batch["ret_obs_vec"] + shift)
    assert torch.allclose(model.predict(same), out, atol=1e-5)
    nearer = dict(batch, query_obs_vec=batch["query_obs_vec"] + shift)
    assert not torch.allclose(model.predict(nearer), out)
    del batch["query_obs_vec"]
    with pytest.raises(ValueError, match="query_obs_vec"):
        model.predict(batch)


def test_a_network_blind_but_for_its_memory_learns_to_copy(tmp_path) -> None:
    """No image, no instruction, fragments without their task's vectors: the copy task's target is the
    first fragment's actions, so only reading the memory lowers the loss (a chance level near 1)."""
    from raea.train.trainer import TrainConfig, Trainer

    cfg = tiny_config(
        fragment_tokens="status",
        use_observation=False,
        use_instruction=False,
        d_model=32,
        chunk=1,
        fragment_length=2,
    )
    torch.manual_seed(0)
    model = RAEAGenerator(cfg)
    task = SyntheticCopyTask(cfg, action_dims=2)
    tc = TrainConfig(steps=150, batch_size=32, lr=3e-3, progress=False, checkpoint_every=10**6, threads=1)
    Trainer(model.train(), task, tc, tmp_path, tensorboard=False).train()
    with torch.no_grad():
        assert float(model.eval()(task.batch(10**6, 64))[0]) < 0.2
