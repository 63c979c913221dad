"""Trainer: retrieval must matter (known answer), exact resume, checkpoints, schedule, presets."""

import pytest
import torch
from safetensors.torch import load_file

from raea.errors import UserError
from raea.policy.modeling_raea import RAEAGenerator
from raea.testing import SyntheticCopyTask, tiny_config
from raea.train.trainer import (
    PRESETS,
    TrainConfig,
    Trainer,
    get_preset,
    latest_checkpoint,
    linear_warmup_decay,
)


def _fit(tmp_path, reading: str, k: int, steps: int = 150) -> float:
    cfg = tiny_config(cross_attention=reading, k=k, d_model=32, chunk=1, fragment_length=2)
    torch.manual_seed(0)
    model = RAEAGenerator(cfg)
    task = SyntheticCopyTask(cfg, action_dims=2)
    tc = TrainConfig(steps=steps, batch_size=32, lr=3e-3, progress=False, checkpoint_every=10**6, threads=1)
    Trainer(model, task, tc, tmp_path / f"{reading}-{k}", tensorboard=False).train()
    model.eval()
    with torch.no_grad():
        return sum(float(model(task.batch(10**6 + i, 64))[0]) for i in range(4)) / 4


def test_retrieval_must_matter(tmp_path) -> None:
    """The target is the retrieved fragment's action; the main input is noise (target variance 1)."""
    with_standard = _fit(tmp_path, "standard", k=2)
    with_literal = _fit(tmp_path, "literal", k=2)
    without = _fit(tmp_path, "standard", k=0)
    assert with_standard < 0.1, with_standard
    assert with_literal < 0.1, with_literal
    assert without > 0.7, without


def _state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.state_dict().items()}


@pytest.mark.parametrize("reading", ["standard", "literal"])
def test_two_plus_resume_two_equals_four(tmp_path, reading: str) -> None:
    cfg = tiny_config(cross_attention=reading, dropout=0.1)  # dropout: the RNG state must resume too
    task = SyntheticCopyTask(cfg)
    tc = TrainConfig(steps=4, batch_size=8, progress=False, checkpoint_every=2, threads=1)

    torch.manual_seed(0)
    straight = RAEAGenerator(cfg)
    Trainer(straight, task, tc, tmp_path / "a", tensorboard=False).train()

    torch.manual_seed(0)
    first = RAEAGenerator(cfg)
    Trainer(first, task, tc, tmp_path / "b", tensorboard=False).train(until=2)
    torch.manual_seed(123)  # a different init and RNG: everything must come from the checkpoint
    resumed = RAEAGenerator(cfg)
    trainer = Trainer(resumed, task, tc, tmp_path / "b", tensorboard=False)
    assert trainer.step == 2
    trainer.train()
    a, b = _state(straight), _state(resumed)
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    ckpt = latest_checkpoint(tmp_path / "b")
    assert ckpt is not None and ckpt.name == "step-00000004"
    assert torch.equal(load_file(str(ckpt / "model.safetensors"))["readouts"], b["readouts"])


def test_tensorboard_and_extra_files(tmp_path) -> None:
    cfg = tiny_config()
    tc = TrainConfig(steps=3, batch_size=4, progress=True, checkpoint_every=10, log_every=1, threads=1)

    def extra(folder):
        (folder / "config.json").write_text("{}")

    Trainer(RAEAGenerator(cfg), SyntheticCopyTask(cfg), tc, tmp_path, write_extra=extra).train()
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    assert (latest_checkpoint(tmp_path) / "config.json").is_file()


def test_schedule_warmup_then_linear_decay() -> None:
    f = linear_warmup_decay(100, 0.02)
    assert [f(0), f(1)] == [0.5, 1.0]
    assert f(51) == pytest.approx(49 / 98)
    assert f(100) == 0.0


def test_presets() -> None:
    assert PRESETS["paper"].lr == 3e-5 and PRESETS["paper"].weight_decay == 1e-6
    assert PRESETS["paper"].warmup_frac == 0.02 and PRESETS["paper"].grad_clip == 1.0
    with pytest.raises(UserError, match="'paper'"):
        get_preset("papr")
    with pytest.raises(UserError, match="steps.*0"):
        TrainConfig(steps=0)
    assert TrainConfig(lr=0.5).optim.lr == 0.5
