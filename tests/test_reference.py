"""Reference outputs of a small fixed run (tests/reference/produce.py): the code's behaviour must not move.

On the machine that wrote ``tests/reference/reference.json`` (same CPU, flags and numeric libraries) every
output must be identical bit for bit: the frames of a 2-episode collection, a bank's vectors, the weights
after 20 training steps and the actions of 2 rollouts. Elsewhere, floating-point kernels differ (ONNX
Runtime, PyTorch and rendering pick other code paths on other CPUs), so the same outputs are compared
within tolerances that a behaviour change would exceed.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from reference.produce import REFERENCE, machine, run


@pytest.fixture(scope="module")
def outputs(tmp_path_factory):
    return run(tmp_path_factory.mktemp("reference"))


@pytest.fixture(scope="module")
def reference():
    return json.loads(REFERENCE.read_text())


def _same_machine(reference: dict) -> bool:
    return reference["machine"] == machine()


@pytest.mark.parametrize("part", ["frames", "bank_vectors", "weights", "rollout_actions"])
def test_outputs_match_the_reference(outputs, reference, part):
    got, want = outputs[part], reference[part]
    if _same_machine(reference):
        assert got["sha256"] == want["sha256"], f"{part} moved on the machine that recorded it"
        return
    if part == "frames":
        assert got["episodes"] == want["episodes"]  # the experts act on the state: physics is exact
        np.testing.assert_allclose(got["mean_pixel"], want["mean_pixel"], atol=0.5)
    elif part == "bank_vectors":
        assert got["shape"] == want["shape"]
        np.testing.assert_allclose(got["sum"], want["sum"], atol=1e-3)
        np.testing.assert_allclose(got["first"], want["first"], atol=1e-4)
    elif part == "weights":
        assert sorted(got["norms"]) == sorted(want["norms"])
        for name, norm in want["norms"].items():
            np.testing.assert_allclose(got["norms"][name], norm, rtol=1e-3, err_msg=name)
    else:  # closed loop amplifies last-bit differences: compare the first chunks only
        for a, b in zip(got["actions"], want["actions"], strict=True):
            np.testing.assert_allclose(np.asarray(a)[:8], np.asarray(b)[:8], atol=2e-2)
