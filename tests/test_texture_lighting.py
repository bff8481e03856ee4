"""The simulator's --light-seed: the same capture under another room lighting (for regional-fit's
lighting-invariance evaluation, scripts/eval_texture_lighting.py)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from hifihead.synth import simulator, trajectory
from hifihead.synth.scene import head_from_model

SKIN = (0.55, 0.38, 0.3)


@pytest.fixture(scope="module")
def head(ict_model):
    albedo = np.full((64, 64, 3), SKIN, np.float32)
    return head_from_model(ict_model, ict_model.mean, albedo, {}, SKIN, "population", "test head")


def test_light_seed_changes_the_lighting_only(head):
    cfg = simulator.SimConfig(protocol=trajectory.Protocol(n_frames=6, blinks=0, mouth_openings=0), seed=5)
    relit = dataclasses.replace(cfg, light_seed=11)
    a, b = simulator.plan_capture(head, cfg), simulator.plan_capture(head, relit)
    assert all(np.array_equal(a.angles[k], b.angles[k]) for k in a.angles)
    assert np.array_equal(a.wb, b.wb) and a.exposure == b.exposure
    assert not np.allclose(a.light["sh"], b.light["sh"])
    fa, fb = simulator.render_frame(head, cfg, a, 2), simulator.render_frame(head, relit, b, 2)
    assert np.array_equal(fa["depth"], fb["depth"])                    # same pose, same noise
    face = fa["depth"] > 0
    assert np.abs(fa["color"].astype(float) - fb["color"].astype(float))[face].mean() > 2.0
    # the default (no light seed) is the capture as before, and a light seed is deterministic
    again = simulator.plan_capture(head, dataclasses.replace(cfg, light_seed=11))
    assert np.array_equal(again.light["sh"], b.light["sh"])
    assert np.array_equal(simulator.plan_capture(head, cfg).light["sh"], a.light["sh"])
