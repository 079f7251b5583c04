"""The same numbers as sb3_conther 0.3.0, bit for bit, and older saved models that load and act as before."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from sb3_contrib import TQC

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextWindowWrapper
from tests import fingerprints

DATA = Path(__file__).resolve().parent / "data"
RECORD = json.loads((DATA / "fingerprints_0.3.0.json").read_text())


@pytest.mark.parametrize("case", list(RECORD["cases"]))
def test_training_gives_0_3_0s_numbers(case: str) -> None:
    """Seeded short runs: every parameter, the actions and the critic values of 0.3.0 (5afc89c)."""
    expected, got = RECORD["cases"][case], fingerprints.fingerprint(case)
    assert got["n_updates"] == expected["n_updates"]
    if fingerprints.machine_tag() != RECORD["machine"]:
        # Other CPU kernels round differently: the same model, to float precision.
        np.testing.assert_allclose(got["actions"], expected["actions"], atol=1e-4)
        assert got["parameter_sum"] == pytest.approx(expected["parameter_sum"], rel=1e-4)
        pytest.skip(f"bit-for-bit needs {RECORD['machine']}; this is {fingerprints.machine_tag()} (close to 1e-4: checked)")
    assert got["parameters"] == expected["parameters"]
    assert got["actions_hash"] == expected["actions_hash"] and got["q_hash"] == expected["q_hash"]


@pytest.mark.parametrize(
    ("name", "algo"), [("conther_0.2.0_reach_k3", CONTHER), ("conther_0.3.0_reach_k3", CONTHER), ("tqc_0.3.0_reach_k3", TQC)]
)
def test_models_saved_by_older_versions_load_and_act_as_before(name: str, algo: type) -> None:
    saved = np.load(DATA / "legacy" / f"{name}.npz")
    obs = {key.removeprefix("obs_"): saved[key] for key in saved.files if key.startswith("obs_")}
    model = algo.load(DATA / "legacy" / f"{name}.zip", env=ContextWindowWrapper(gym.make("UR3Reach-v0"), 3), device="cpu")
    actions, _ = model.predict(obs, deterministic=True)
    if fingerprints.machine_tag() != RECORD["machine"] or "0.2.0" in name:
        # 0.3.0 reordered float operations in the encoder: 0.2.0's models act the same to float rounding
        # (6e-8 here, against 0 when 0.2.0's own code reloads them).
        np.testing.assert_allclose(actions, saved["actions"], atol=1e-6)
    else:
        np.testing.assert_array_equal(actions, saved["actions"])
