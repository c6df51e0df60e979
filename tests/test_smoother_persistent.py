"""Persistent landmarks (estimator/smoother_persistent.py): the bookkeeping on its own, then the smoother on a
lockstep figure-8 (landmark camera, default sensors): returning points re-identified with the right landmark,
bounded drift, and the newest state's marginal covariance equal to iSAM2's own."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import estimator.smoother as smoother_module
from estimator.smoother import Smoother, SmootherError, SmootherOptions, V, X, marginal_covariance
from estimator.smoother_persistent import PersistentLandmarks
from phonepilot.vio_data import fly, replay

RNG = np.random.default_rng(7)


def _desc() -> np.ndarray:
    return RNG.integers(0, 256, 32, dtype=np.uint8)


def _pl(capacity: int = 3) -> PersistentLandmarks:
    return PersistentLandmarks(capacity, radius=0.05, max_hamming=64, ratio=0.8)


def test_capacity_evicts_the_landmark_seen_longest_ago():
    pl = _pl(3)
    for j, t in [(10, 1.0), (11, 2.0), (12, 3.0)]:
        assert pl.admit(j, np.array([0.0, 0.0, 2.0]), _desc(), t) is None
    pl.seen(10, 4.0, np.array([0.0, 0.0, 2.0]))
    assert pl.admit(13, np.array([0.0, 0.0, 2.0]), _desc(), 5.0) == 11  # 10 was seen again at 4 s
    assert sorted(pl.last_seen) == [10, 12, 13] and 11 not in pl.points.points


def test_a_new_track_takes_a_free_landmark_by_appearance_and_frees_it_when_it_ends():
    pl = _pl()
    d = _desc()
    pl.admit(5, np.array([0.1, 0.0, 2.0]), d, 1.0)  # camera at the origin looking along +z: xy (0.05, 0)
    R, p = np.eye(3), np.zeros(3)
    xy = np.array([[0.05, 0.001]])
    assert pl.match(R, p, [77], xy, d[None], busy={5}, min_depth=0.1, max_depth=10.0) == {}  # observed now
    other = d ^ np.uint8(0xFF)  # every bit flipped
    assert pl.match(R, p, [77], xy, other[None], busy=set(), min_depth=0.1, max_depth=10.0) == {}
    assert pl.match(R, p, [77], xy, d[None], busy=set(), min_depth=0.1, max_depth=10.0) == {77: 5}
    assert pl.translate(np.array([3, 77])).tolist() == [3, 5]
    assert pl.match(R, p, [78], xy, d[None], busy=set(), min_depth=0.1, max_depth=10.0) == {}  # taken
    assert pl.translate(np.array([3])).tolist() == [3]  # track 77 ended: 5 is free again
    assert pl.alias == {} and pl.match(R, p, [78], xy, d[None], set(), 0.1, 10.0) == {78: 5}


def test_negative_capacity_is_refused():
    with pytest.raises(SmootherError, match="persistent_landmarks"):
        Smoother(SmootherOptions(persistent_landmarks=-1))


@pytest.fixture(scope="module")
def noisy():
    return fly(False, 40.0)


def _run(data, options, monkeypatch=None):
    sm = Smoother(options)
    out, keyframes = replay(data, sm, 2.9)
    e = np.array([est.p_w - tru.p_w for est, tru in out])
    return sm, float(np.sqrt(np.mean(np.sum(e ** 2, axis=1)))), keyframes


def test_returning_points_are_reidentified_with_their_own_landmark_and_the_drift_shrinks(noisy, monkeypatch):
    """37 s of figure-8 at 0.9 m/s from the ground: with 40 persistent landmarks, returning tracks join the
    landmark of the same room point (the simulator's association), and the position error (RMS over every
    frame, no alignment) is smaller than without."""
    pairs = []
    real = smoother_module.PersistentLandmarks.match

    def spy(self, *a, **k):
        out = real(self, *a, **k)
        pairs.extend(out.items())
        return out

    monkeypatch.setattr(smoother_module.PersistentLandmarks, "match", spy)
    sm, ate_on, _ = _run(noisy, SmootherOptions(persistent_landmarks=40))
    monkeypatch.undo()
    _, ate_off, _ = _run(noisy, SmootherOptions(persistent_landmarks=0))
    of = noisy["landmark_of"]
    right = sum(of[tid] == of[mid] for tid, mid in pairs)
    print(f"re-identified {len(pairs)}, right {right}; ATE {ate_off * 1e3:.1f} -> {ate_on * 1e3:.1f} mm")
    assert sm.health["resets"] == 0 and sm.health["persistent"] == 40
    assert len(pairs) > 50 and right >= 0.97 * len(pairs)
    assert ate_on < 0.85 * ate_off


def test_newest_state_covariance_equals_isam2s_joint_marginal(noisy, monkeypatch):
    """The re-eliminated marginal of (X, V) equals ISAM2.jointMarginalCovariance (the dense prior of the
    persistent landmarks included) to 1e-8 relative, at every keyframe of 12 s."""
    worst = []
    real = Smoother._covariance

    def check(self, i, pose):
        isam = self._smoother.getISAM2()
        ref = isam.jointMarginalCovariance([X(i), V(i)]).fullMatrix()
        worst.append(np.abs(marginal_covariance(isam, [X(i), V(i)]) - ref).max() / np.abs(ref).max())
        return real(self, i, pose)

    monkeypatch.setattr(Smoother, "_covariance", check)
    sm = Smoother(replace(SmootherOptions(), persistent_landmarks=20, window_s=1.5))
    replay(noisy, sm, 2.9, 15.0)
    assert len(worst) == sm.health["keyframes"] > 50 and sm.health["persistent"] > 0
    assert max(worst) < 1e-8


def test_the_batch_of_the_same_graph_is_at_least_as_good(noisy):
    """The whole recorded graph (persistent landmarks are the same keys, so the same data association) optimised
    at once: a lower error and a keyframe ATE below the fixed-lag one (measured 3.0 against 11.9 mm: issue 3's
    1.15 x + 3 mm optimality bound is not met here)."""
    from estimator.batch import optimize_batch, position_ate

    sm = Smoother(SmootherOptions(record_graph=True))
    _, keyframes = replay(noisy, sm, 2.9)
    res = optimize_batch(sm.recorded)
    log = noisy["log"]
    fixed_lag = position_ate(keyframes, log["t"], log["p_w"])
    batch = position_ate(res.estimates, log["t"], log["p_w"])
    print(f"keyframe ATE fixed-lag {fixed_lag * 1e3:.1f} mm, batch {batch * 1e3:.1f} mm")
    assert res.error_after < res.error_before
    assert batch < fixed_lag
