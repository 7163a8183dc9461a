"""
The code reproduces, bit for bit, the parameters it trained when ``tests/fingerprints.json`` was recorded.

Every setting of :data:`tests.fingerprints.SETTINGS` (a base setting and one-at-a-time variations of eta_mode,
policy_update, analytic_scaling, normalize_advantage, the fused critic, twin critics with target policy smoothing,
async_critic with fork and VecNormalize) is trained for a few iterations and its fingerprint (sha256 of the raw bytes
of the policy's state_dict, of the critic's, V_phi's and the Adam actor's optimizer states and of VecNormalize's
statistics) compared with the recorded one. The settings, the training and the fingerprint are defined in
``tests/fingerprints.py`` only, which is also the recorder.

What a mismatch means: the code no longer computes the same floating-point operations in the same order from the same
random draws. That is expected of a change of behaviour (a fix, a new default) and must not happen in a refactor that
keeps behaviour (reordering a sum, drawing random numbers in another order, a different but "equivalent" formula all
break it). The message lists the components and tensors that differ and the relative differences of sums and norms
of each parameter group: ~1e-7 is rounding (operations reordered), larger is a different computation. It also says
when torch or numpy differ from the versions recorded, which alone can change the bits (CI pins torch 2.13.0).

A setting whose result changes on purpose is re-recorded, with a note that says why, from a clean checkout of the commit
that changes it (``git worktree add``; never from a working tree with others' edits)::

    cd CHECKOUT && PYTHONPATH=. python -m tests.fingerprints --output /path/to/tests/fingerprints.json \\
        --settings NAME --note "NAME=why it changed (commit, issue)"

The note goes in the setting's ``notes`` field of the JSON, with the commit it was recorded from.
"""

import json
from typing import Any

import numpy as np
import pytest
import torch as th

from tests.fingerprints import FINGERPRINTS_PATH, SETTINGS, fingerprint, train, versions

RECORDED: dict[str, Any] = json.loads(FINGERPRINTS_PATH.read_text())


def _differences(recorded: dict[str, Any], current: dict[str, Any]) -> str:
    """:return: a description of what differs between a recorded and a current fingerprint"""
    lines = []
    components = [name for name in recorded["hashes"] if current["hashes"].get(name) != recorded["hashes"][name]]
    lines.append(f"components that differ: {components}")
    tensors = [name for name, digest in recorded["tensor_hashes"].items() if current["tensor_hashes"].get(name) != digest]
    missing = sorted(set(recorded["tensor_hashes"]) ^ set(current["tensor_hashes"]))
    lines.append(f"state_dict tensors that differ ({len(tensors)} of {len(recorded['tensor_hashes'])}): {tensors}")
    if missing:
        lines.append(f"state_dict tensors in one only: {missing}")
    lines.append(f"{'summary':<32} {'recorded':>22} {'now':>22} {'relative difference':>20}")
    for name, old in recorded["summaries"].items():
        new = current["summaries"].get(name, float("nan"))
        relative = abs(new - old) / max(abs(old), 1e-300)
        lines.append(f"{name:<32} {old:>22.15g} {new:>22.15g} {relative:>20.3g}")
    changed = {name: (want, versions()[name]) for name, want in RECORDED["versions"].items() if versions()[name] != want}
    if changed:
        lines.append(
            f"versions differ from the recorded ones (recorded, now): {changed}; torch/numpy alone can change the bits"
        )
    return "\n".join(lines)


def test_recorded_settings_are_the_defined_ones():
    """Every setting is recorded, and with its current definition (a changed setting must be re-recorded)."""
    assert list(RECORDED["settings"]) == list(SETTINGS)
    for name, setting in SETTINGS.items():
        assert RECORDED["settings"][name]["config"] == setting.config(), f"{name} changed since it was recorded"


@pytest.mark.parametrize("name", list(SETTINGS))
def test_fingerprint(name: str):
    assert th.get_num_threads() == 1  # tests/conftest.py; the fingerprints were recorded with one thread
    setting = SETTINGS[name]
    recorded = RECORDED["settings"][name]
    current = fingerprint(train(setting), setting)
    note = f" (note: {recorded['notes']})" if recorded["notes"] else ""
    assert current["hashes"] == recorded["hashes"], (
        f"{name}: the trained model differs from the one recorded from commit {recorded['commit']}{note}\n"
        + _differences(recorded, current)
    )
    assert np.isfinite(list(current["summaries"].values())).all()
