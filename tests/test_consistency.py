"""phonepilot.consistency: the chi-square band, the verdict, and (slow) the smoother's NEES over 10 seeds."""
import numpy as np
import pytest

from phonepilot import consistency as cons


def test_band_holds_95_percent_of_averages_of_chi_square_3_draws():
    rng = np.random.default_rng(0)
    for n in (1, 10):
        lo, hi = cons.nees_band(n)
        avg = rng.chisquare(3, size=(40000, n)).mean(axis=1)
        inside = np.mean((avg >= lo) & (avg <= hi))
        assert inside == pytest.approx(0.95, abs=0.006), n
        assert np.mean(avg < lo) == pytest.approx(0.025, abs=0.004)  # two-sided, equal tails
    lo, hi = cons.nees_band(10)
    assert 1.6 < lo < 1.75 and 4.6 < hi < 4.8  # issue 3: "about 1.7 to 4.7"
    with pytest.raises(ValueError, match="at least one run"):
        cons.nees_band(0)


def test_verdict_needs_every_seed_and_the_average_in_the_band(monkeypatch):
    values = {0: 2.0, 1: 4.0, 2: 3.0}
    monkeypatch.setattr(cons, "seed_nees", lambda e, s, seed, est="smoother": {"seed": seed, "nees_position_mean": values[seed]})
    out = cons.consistency([0, 1, 2])
    assert out["nees_position_mean"] == pytest.approx(3.0) and out["inside"]
    assert out["band"] == list(cons.nees_band(3)) and out["chi2_dof"] == 9
    values[1] = 40.0  # an overconfident run drags the average out
    assert not cons.consistency([0, 1, 2])["inside"]
    values[1] = None  # a flight without a NEES (no keyframes in the tracking phase)
    out = cons.consistency([0, 1, 2])
    assert not out["inside"] and out["seeds_without_nees"] == [1]


def test_bad_arguments_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        cons.main(["--seeds", "0"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        cons.main(["--speed", "9"])
    assert e.value.code == 2 and "speed" in capsys.readouterr().err


@pytest.mark.slow
def test_position_nees_over_10_seeds_is_inside_the_chi_square_band():
    """Issue 3, Consistency: the smoother's keyframe position NEES (landmark camera, 0.9 m/s figure-8),
    averaged over 10 seeds, inside the 95 % band of chi-square(30) / 10."""
    out = cons.consistency(range(10), "figure8", 0.9, jobs=2)
    assert not out["seeds_without_nees"], out["per_seed"]
    lo, hi = out["band"]
    per_seed = [round(x, 2) for x in out["nees_position_mean_per_seed"]]
    assert lo <= out["nees_position_mean"] <= hi, (f"mean position NEES {out['nees_position_mean']:.2f} outside "
                                                   f"[{lo:.2f}, {hi:.2f}]; per seed {per_seed}")


@pytest.mark.slow
def test_ekf_position_nees_over_10_seeds_is_at_most_twice_the_chi_square_mean():
    """Issue 4, a fair baseline: the EKF VIO's position NEES (landmark camera, 0.9 m/s figure-8, flown on the
    EKF + UKF), averaged over 10 seeds, at most 2 x 3 (twice the 3-dof mean)."""
    out = cons.consistency(range(10), "figure8", 0.9, jobs=2, estimator="ekf")
    assert out["estimator"] == "ekf" and not out["seeds_without_nees"], out["per_seed"]
    assert out["nees_position_mean"] <= 2 * cons.DOF, [round(x, 2) for x in out["nees_position_mean_per_seed"]]
