"""0.3.0's numbers, bit for bit where the machine is proven, and older saved models that act as before."""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import conther_envs  # noqa: F401
from sb3_conther import CONTHER, ContextWindowWrapper
from tests import fingerprints, machine

DATA = Path(__file__).resolve().parent / "data"
RECORD = json.loads((DATA / "fingerprints_0.3.0.json").read_text())
LEGACY = list(fingerprints.LEGACY.items())


def check_fingerprint(case: str, got: Mapping[str, Any], here: Mapping[str, str]) -> None:
    """
    ``got`` is the model of every record to float precision, and bit for bit that of the record made on ``here``.

    Skips, naming the identity fields that differ, where no record was made on this machine.
    """
    for record in RECORD["machines"]:
        expected = record["cases"][case]
        assert got["n_updates"] == expected["n_updates"]
        # Other CPUs round differently: the same model to float precision (1.2e-7 between two AVX2 makes).
        np.testing.assert_allclose(got["actions"], expected["actions"], atol=1e-4)
        assert got["parameter_sum"] == pytest.approx(expected["parameter_sum"], rel=1e-4)
    record, why = machine.bit_for_bit_with(RECORD["machines"], here)
    if record is None:
        pytest.skip(f"bit for bit only on a recorded machine ({why}); close to 1e-4 to every record: checked")
    expected = record["cases"][case]
    assert got["parameters"] == expected["parameters"]
    assert got["actions_hash"] == expected["actions_hash"] and got["q_hash"] == expected["q_hash"]


@pytest.fixture(scope="module")
def sac_fingerprint() -> dict[str, Any]:
    return fingerprints.fingerprint("sac_context_reach_k3")


@pytest.mark.parametrize("case", list(fingerprints.CASES))
def test_training_gives_0_3_0s_numbers(case: str) -> None:
    """Seeded short runs: every parameter, the actions and the critic values of 0.3.0 (5afc89c)."""
    check_fingerprint(case, fingerprints.fingerprint(case), machine.identity())


def test_every_case_is_recorded_on_every_machine() -> None:
    for record in RECORD["machines"]:
        assert set(record["cases"]) == set(fingerprints.CASES), record["written_by"]


def test_another_cpu_of_the_same_capability_checks_to_tolerance_and_says_which_identity_differs(
    sac_fingerprint: dict[str, Any],
) -> None:
    """The failure this guards against: an AVX2 CPU of another make rounds SAC's step differently (1.2e-7)."""
    recorded = RECORD["machines"][0]["machine"]
    other = {**recorded, "cpu": "an AVX2 CPU of another make"}  # differs from the recorded one, whatever that is
    perturbed = {**sac_fingerprint, "parameters": {key: "0" * 64 for key in sac_fingerprint["parameters"]}}
    expected_reason = rf"cpu: 'an AVX2 CPU of another make' here, {re.escape(repr(recorded['cpu']))} recorded"
    with pytest.raises(pytest.skip.Exception, match=expected_reason):
        check_fingerprint("sac_context_reach_k3", perturbed, other)
    # The tolerance still bites: a model off by more than float rounding fails on any machine.
    wrong = {**sac_fingerprint, "actions": (np.asarray(sac_fingerprint["actions"]) + 1e-3).tolist()}
    with pytest.raises(AssertionError):
        check_fingerprint("sac_context_reach_k3", wrong, other)


def test_the_recording_machine_checks_bit_for_bit(sac_fingerprint: dict[str, Any]) -> None:
    """With the recorded identity (faked here on other machines), a hash off by one bit fails."""
    recorded = RECORD["machines"][0]["machine"]
    expected = RECORD["machines"][0]["cases"]["sac_context_reach_k3"]
    # The recorded model itself, to float precision of every record, passes bit for bit on its machine ...
    check_fingerprint("sac_context_reach_k3", {**sac_fingerprint, **expected}, recorded)
    # ... and one parameter's hash changed fails there, though it is the same model to float precision.
    parameters = dict(expected["parameters"])
    parameters[next(iter(parameters))] = "0" * 64
    with pytest.raises(AssertionError):
        check_fingerprint("sac_context_reach_k3", {**sac_fingerprint, **expected, "parameters": parameters}, recorded)


def test_a_record_without_the_cpu_never_checks_bit_for_bit() -> None:
    """The first record (2026-12-17) kept only torch's tag: no machine can prove it is that one."""
    first = RECORD["machines"][-1]
    assert "cpu" not in first["machine"]
    here = {**machine.identity(), **first["machine"]}
    record, why = machine.bit_for_bit_with([first], here)
    assert record is None and "cpu: " in why and "not recorded" in why


def test_identity_names_what_decides_rounding() -> None:
    here = machine.identity()
    assert set(here) == {
        *("torch", "arch", "cpu_capability", "cpu", "cache", "simd", "blas", "onednn", "mujoco", "numpy", "kernel_env")
    }
    assert all(isinstance(value, str) and value for value in here.values())
    assert machine.differences(here, here) == []
    assert machine.differences({**here, "blas": "2025.0"}, here) == [f"blas: {here['blas']!r} here, '2025.0' recorded"]


@pytest.mark.parametrize(("name", "algo"), LEGACY)
def test_models_saved_by_older_versions_load_and_act_as_before(name: str, algo: type) -> None:
    saved = np.load(DATA / "legacy" / f"{name}.npz")
    actions = fingerprints.legacy_actions(name)
    # The actions saved beside the model, to float rounding: 0.3.0 reordered float operations in the encoder,
    # so 0.2.0's models act the same to 6e-8; other CPUs round differently.
    np.testing.assert_allclose(actions, saved["actions"], atol=1e-6)
    record, why = machine.bit_for_bit_with(RECORD["machines"], machine.identity())
    if record is None:
        pytest.skip(f"bit for bit only on a recorded machine ({why}); close to 1e-6: checked")
    # Bit for bit what 0.3.0's code does with this file on this machine.
    assert fingerprints._hex(actions) == record["loaded_actions"][name]


@pytest.mark.parametrize("name", [name for name, algo in LEGACY if algo is CONTHER])
def test_models_saved_by_older_versions_keep_the_settings_they_were_trained_with(name: str) -> None:
    """All three were trained with gamma 0.99 and 10 gradient steps after each episode, not today's defaults."""
    model = CONTHER.load(DATA / "legacy" / f"{name}.zip", env=ContextWindowWrapper(gym.make("UR3Reach-v0"), 3), device="cpu")
    assert (model.gamma, model.gradient_steps, model.tau, model.batch_size) == (0.99, 10, 0.05, 32)
    assert (model.train_freq.frequency, model.train_freq.unit.value) == (1, "episode")
    assert (model.action_l2, model.actor_q, model.target_update) == (1.0, "min", "episode")
    # Their exploration was the action noise they were saved with, and nothing more.
    assert model.exploration_noise == 0.0 and model.action_noise is not None
    np.testing.assert_array_equal(model.action_noise._sigma, 0.2 * np.ones(6))
