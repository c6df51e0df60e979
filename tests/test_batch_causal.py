"""The causal batch (estimator/batch_causal.py): a recording cut after an update is the recording a shorter run
would have made, its optimum is that run's batch, and the last cut is the full batch; plus bad input."""
from __future__ import annotations

import numpy as np
import pytest

from estimator.batch import BatchError, optimize_batch
from estimator.batch_causal import causal_estimates, prefix
from estimator.smoother import Recording, Smoother, SmootherOptions
from phonepilot.vio_data import fly, replay

T_START, T_SHORT, T_LONG = 2.9, 10.0, 16.0


def run(data: dict, t_end: float) -> Smoother:
    sm = Smoother(SmootherOptions(record_graph=True))
    replay(data, sm, T_START, t_end)
    assert sm.health["resets"] == 0
    return sm


@pytest.fixture(scope="module")
def runs():
    data = fly(False, T_LONG)
    return run(data, T_SHORT), run(data, T_LONG)


def test_a_cut_is_the_recording_of_the_shorter_run(runs):
    """Cut after the update of the short run's last keyframe, the long run's recording holds exactly the short
    run's factors (the same count, the same error at the same values) and keyframes, and optimises to the same
    keyframe states."""
    short, long_ = runs
    t_last, key_last, n_short = short.recorded.checkpoints[-1]
    n = next(i for i, (t, k, _) in enumerate(long_.recorded.checkpoints) if k == key_last)
    assert long_.recorded.checkpoints[n][0] == pytest.approx(t_last, abs=1e-12)
    cut = prefix(long_.recorded, n)
    assert cut.graph.size() == short.recorded.graph.size() == n_short
    assert cut.graph.error(short.recorded.latest) == pytest.approx(
        short.recorded.graph.error(short.recorded.latest), rel=1e-12)
    assert cut.keyframe_t == short.recorded.keyframe_t
    a, b = optimize_batch(cut).estimates, optimize_batch(short.recorded).estimates
    assert [e.t for e in a] == [e.t for e in b]
    dp = max(np.linalg.norm(x.p_w - y.p_w) for x, y in zip(a, b))
    assert dp < 1e-4, dp  # the same optimum from two starts (the long run's later values, the short run's own)


def test_the_last_cut_is_the_full_batch(runs):
    _, long_ = runs
    rec = long_.recorded
    t_last = rec.checkpoints[-1][0]
    ca = causal_estimates(rec, every_s=1.0, t_from=t_last)
    full = optimize_batch(rec).estimates
    assert len(ca) == 1 and ca[0].t == pytest.approx(full[-1].t, abs=1e-12)
    assert np.linalg.norm(ca[0].p_w - full[-1].p_w) < 1e-9
    assert np.allclose(ca[0].v_w, full[-1].v_w, atol=1e-9)


def test_samples_are_spaced_and_each_is_its_cut_newest_keyframe(runs):
    """One estimate per every_s from t_from, each at an update's keyframe time, and each equal to the newest
    keyframe of its own cut optimised alone."""
    _, long_ = runs
    rec = long_.recorded
    ca = causal_estimates(rec, every_s=2.0, t_from=8.0)
    t = np.array([e.t for e in ca])
    assert len(ca) >= 3 and t[0] >= 8.0 and np.all(np.diff(t) >= 2.0 - 1e-9)
    cp_t = [c[0] for c in rec.checkpoints]
    n = cp_t.index(ca[1].t)
    own = optimize_batch(prefix(rec, n)).estimates[-1]
    assert own.t == ca[1].t and np.linalg.norm(own.p_w - ca[1].p_w) < 1e-9


def test_bad_input(runs):
    _, long_ = runs
    with pytest.raises(BatchError, match="every_s"):
        causal_estimates(long_.recorded, every_s=0.0)
    with pytest.raises(BatchError, match="checkpoints"):
        causal_estimates(Recording())
    with pytest.raises(BatchError, match="outside"):
        prefix(long_.recorded, len(long_.recorded.checkpoints))
