"""The batch reference (estimator/batch.py) on the fixed-lag smoother's recorded graph: a short lockstep flight
(default phone IMU, 0.5 px landmark camera) from the ground through take-off, hover and 5 s of the 0.9 m/s
figure-8. The batch is the optimum of that graph: lower error than the fixed-lag values, the same optimum from
two starts, not a worse trajectory; plus bad input."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

from estimator.batch import (BatchError, batch_ate, keyframe_estimates, merge_reidentified, optimize_batch,
                             position_ate)
from estimator.smoother import Recording, Smoother, SmootherOptions
from estimator.types import NavEstimate
from phonepilot.vio_data import fly, replay

T_START, DURATION = 2.9, 16.0


def run(data: dict, smoother: Smoother, t_end: float = DURATION):
    """Initialise at the truth at T_START, feed IMU up to each frame + 20 ms and the frames up to t_end; return
    the smoother, its online keyframe estimates (what add_frame returned at keyframes) and the landmark map's
    re-identifications {L(j): L(map id)}."""
    _, kfs = replay(data, smoother, T_START, t_end)
    return smoother, kfs, dict(smoother.recorded.same_point)


def L(j: int) -> int:
    return gtsam.symbol("l", j)


@pytest.fixture(scope="module")
def data():
    return fly(False, DURATION)


@pytest.fixture(scope="module")
def flown(data):
    # the prior map's path: its priors and their merging are what these tests check (persistent landmarks would
    # keep those points in the smoother instead; tests/test_smoother_persistent.py has their batch)
    sm, kfs, links = run(data, Smoother(SmootherOptions(record_graph=True, landmark_map=True, persistent_landmarks=0)))
    assert sm.health["resets"] == 0
    return sm, kfs, links


@pytest.fixture(scope="module")
def batch(flown):
    return optimize_batch(flown[0].recorded, covariance=True, same_point=flown[2])


def test_batch_is_the_optimum_of_the_recorded_graph(flown, batch):
    """Its error is below that of the fixed-lag values on the same graph (measured about 22800 -> 5000), and a
    second LM run from it finds nothing to improve."""
    rec = flown[0].recorded
    literal = optimize_batch(rec, same_point={})  # the recorded graph as it is, map priors and all
    e_fixed_lag = rec.graph.error(rec.latest)
    assert literal.error_before == pytest.approx(e_fixed_lag, rel=1e-12)
    for res in (literal, batch):
        assert res.error_after == pytest.approx(res.graph.error(res.values), rel=1e-12)
        assert res.error_after < 0.9 * res.error_before, (res.error_after, res.error_before)
        assert res.iterations >= 1
        again = gtsam.LevenbergMarquardtOptimizer(res.graph, res.values, gtsam.LevenbergMarquardtParams()).optimize()
        assert res.graph.error(again) > res.error_after * (1 - 1e-5)


def test_both_starts_reach_the_same_optimum(flown, batch):
    """From the guesses at insertion (error about 2e6) LM reaches the optimum found from the fixed-lag values."""
    other = optimize_batch(flown[0].recorded, initial="initial", same_point=flown[2])
    assert other.error_before > 10 * batch.error_after
    assert other.error_after == pytest.approx(batch.error_after, rel=1e-5)
    dp = max(np.linalg.norm(a.p_w - b.p_w) for a, b in zip(other.estimates, batch.estimates))
    assert dp < 1e-4, dp


def test_keyframes_match_the_smoother(flown, batch):
    """One estimate per keyframe, the initial state included, at the smoother's keyframe times, with its
    landmarks; the covariance of the last keyframe is a (9, 9) SPD matrix close to the smoother's."""
    sm, kfs, _ = flown
    assert batch.keyframes == len(batch.estimates) == sm.health["keyframes"] + 1
    t = np.array([e.t for e in batch.estimates])
    assert np.all(np.diff(t) > 0)
    assert np.array_equal(t[1:], [e.t for e in kfs])
    n_l = sum(1 for k in sm.recorded.graph.keyVector() if gtsam.Symbol(k).chr() == ord("l"))
    assert batch.landmarks == n_l - batch.merged > 20
    cov = batch.estimates[-1].cov
    assert cov.shape == (9, 9) and np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > 0)
    assert all(e.cov is None for e in batch.estimates[:-1])
    s_batch, s_fl = np.sqrt(np.diag(cov)[3:6]), np.sqrt(np.diag(kfs[-1].cov)[3:6])
    assert np.all(s_batch < 2 * s_fl) and np.all(s_batch > 0.5 * s_fl), (s_batch, s_fl)


def test_batch_trajectory_is_not_worse_than_the_fixed_lag(data, flown, batch):
    """Position ATE against the truth at the same keyframe times: the batch (measured 3.7 mm) against the
    online fixed-lag estimates (17.9 mm, take-off included) and the final fixed-lag values (8.3 mm)."""
    sm, kfs, _ = flown
    log = data["log"]
    online = batch_ate(sm.recorded, log["t"], log["p_w"], kfs, batch)
    final = batch_ate(sm.recorded, log["t"], log["p_w"], None, batch)
    print("ATE [m]: online", online, "final fixed-lag values", final)
    assert online["keyframes"] == len(kfs) and final["keyframes"] == len(batch.estimates)
    assert online["batch_ate_m"] < 0.01
    assert online["batch_ate_m"] <= online["fixed_lag_ate_m"] + 1e-3
    assert final["batch_ate_m"] <= final["fixed_lag_ate_m"] + 1e-3


def test_a_recording_with_a_guarded_reset(data, monkeypatch):
    """A GTSAM failure injected at keyframe 30: the failed update is not in the graph, a prior on the reset
    state is; the batch still optimises the whole run and keeps every keyframe."""
    real, calls = Smoother._update, {"n": 0}

    def flaky(self, g, vals, stamps):
        calls["n"] += 1
        if calls["n"] == 30:
            raise RuntimeError("Indeterminate linear system detected (injected)")
        real(self, g, vals, stamps)

    monkeypatch.setattr(Smoother, "_update", flaky)
    sm, kfs, links = run(data, Smoother(SmootherOptions(record_graph=True, landmark_map=True, persistent_landmarks=0)),
                         t_end=12.0)
    assert sm.health["resets"] == 1
    res = optimize_batch(sm.recorded, same_point=links)
    assert res.keyframes == sm.health["keyframes"] + sm.health["resets"] + 1
    assert res.error_after < res.error_before
    log = data["log"]
    assert position_ate(res.estimates, log["t"], log["p_w"]) < 0.02


def test_bad_input_raises_batch_error(flown):
    with pytest.raises(BatchError, match="no keyframes"):
        optimize_batch(Recording())
    with pytest.raises(BatchError, match="record_graph"):
        optimize_batch(Smoother().recorded)
    with pytest.raises(BatchError, match="initial"):
        optimize_batch(flown[0].recorded, initial="truth")
    with pytest.raises(BatchError, match="max_iterations"):
        optimize_batch(flown[0].recorded, max_iterations=0)
    assert issubclass(BatchError, ValueError)


def test_position_ate_and_matching():
    """A constant 3-4-0 mm offset is an ATE of exactly 5 mm, the truth interpolated between its samples;
    estimates off the truth's span or off every keyframe time are refused."""
    tt = np.array([0.0, 1.0, 2.0])
    tp = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 2.0, 0.0]])
    est = [NavEstimate(t, np.eye(3), np.array([x + 3e-3, y + 4e-3, 0.0]), np.zeros(3))
           for t, x, y in [(0.5, 0.5, 0.0), (1.5, 1.0, 1.0), (2.0, 1.0, 2.0)]]
    assert position_ate(est, tt, tp) == pytest.approx(5e-3, abs=1e-12)
    with pytest.raises(BatchError, match="leave the truth"):
        position_ate([NavEstimate(2.5, np.eye(3), np.zeros(3), np.zeros(3))], tt, tp)
    with pytest.raises(BatchError, match="truth_t"):
        position_ate(est, tt, tp[:, :2])
    with pytest.raises(BatchError, match="increasing"):
        position_ate(est, tt[::-1], tp)
    assert keyframe_estimates(gtsam.Values(), {gtsam.symbol("x", 0): 0.0}) == []


def test_batch_ate_needs_common_keyframes(data, flown, batch):
    log = data["log"]
    off = [NavEstimate(e.t + 0.01, e.R_wb, e.p_w, e.v_w) for e in flown[1]]
    with pytest.raises(BatchError, match="no fixed-lag estimate"):
        batch_ate(flown[0].recorded, log["t"], log["p_w"], off, batch)


def test_reidentified_landmarks_are_merged(flown, batch):
    """On the flight: every map prior belongs to a re-identification and goes; each re-identified landmark
    becomes the landmark it re-identifies (no key left, its projection factors moved)."""
    rec, links = flown[0].recorded, flown[2]
    n_priors = sum(1 for n in range(rec.graph.size()) if isinstance(rec.graph.at(n), gtsam.PriorFactorPoint3))
    assert len(links) > 0 and n_priors == len(links) and batch.merged == len(links) and batch.map_priors == 0
    assert not set(links) & set(batch.graph.keyVector())
    def n_proj(g):
        return sum(1 for n in range(g.size()) if isinstance(g.at(n), gtsam.GenericProjectionFactorCal3_S2))

    assert batch.graph.size() == rec.graph.size() - n_priors
    assert n_proj(batch.graph) == n_proj(rec.graph)
    assert optimize_batch(rec, same_point={}).map_priors == n_priors


def test_merge_reidentified_on_a_small_graph():
    """L(3) re-identifies L(2), which re-identified L(1): both fold into L(1), their priors go, L(1)'s stays;
    an association to a landmark not in the graph is ignored; a cycle is refused."""
    K, noise = gtsam.Cal3_S2(1.0, 1.0, 0.0, 0.0, 0.0), gtsam.noiseModel.Isotropic.Sigma(2, 1e-3)
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorPoint3(L(1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 1.0)))
    for j in (1, 2, 3, 4):
        g.add(gtsam.GenericProjectionFactorCal3_S2(np.zeros(2), noise, gtsam.symbol("x", j), L(j), K))
    for j in (2, 3, 4):
        g.add(gtsam.PriorFactorPoint3(L(j), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
    out, n = merge_reidentified(g, {L(3): L(2), L(2): L(1), L(4): L(9)})
    assert n == 2 and out.size() == g.size() - 2
    lms = {k for k in out.keyVector() if gtsam.Symbol(k).chr() == ord("l")}
    assert lms == {L(1), L(4)}
    assert sum(1 for i in range(out.size()) if list(out.at(i).keys()).count(L(1))) == 4  # prior + 3 projections
    with pytest.raises(BatchError, match="cycle"):
        merge_reidentified(g, {L(2): L(3), L(3): L(2)})
