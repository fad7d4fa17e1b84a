"""The issues' acceptance runs, at full length (`make test-slow`; CI runs the default suite)."""

import numpy as np
import pytest

from duckiesim.experiments import load_scenario, run_scenario

pytestmark = pytest.mark.slow


def _variants(summary):
    return {entry["variant"]: entry for entry in summary["variants"]}


def test_figure8_120s_seeds_0_to_4_meet_the_localization_targets(tmp_path):
    summary, interrupted = run_scenario(load_scenario("original-vs-duckiesim"), tmp_path, progress=False)
    assert not interrupted
    ours = [row for row in summary["runs"] if row["variant"] == "ekf-icp"]
    assert [row["seed"] for row in ours] == [0, 1, 2, 3, 4]
    for row in ours:
        assert row["ate_rmse_m"] <= 0.015 and row["ate_max_m"] <= 0.05 and row["yaw_rmse_deg"] <= 0.5
        assert 1.0 <= row["nees_mean"] <= 6.0 and row["nees_frac_below_chi2_99"] >= 0.9
    assert len([row for row in summary["runs"] if row["variant"] == "ekf-icp-original"]) == 5


def test_kidnapped_40_trials_notice_recover_and_never_claim_a_wrong_pose(tmp_path):
    summary, _ = run_scenario(load_scenario("kidnapped"), tmp_path, progress=False)
    ours = [row for row in summary["runs"] if row["variant"].endswith("/ekf-icp")]
    assert len(ours) == 40
    noticed = np.array([row["kidnap_noticed_after_s"] is not None and row["kidnap_noticed_after_s"] <= 1.0
                        for row in ours])
    recovered = np.array([row["kidnap_recovered_after_s"] is not None and row["kidnap_recovered_after_s"] <= 2.0
                          for row in ours])
    assert noticed.all() and recovered.mean() >= 0.95
    assert max(row["tracking_while_wrong_max_s"] for row in ours) <= 1.0


def test_global_start_40_trials_localize_within_3s(tmp_path):
    summary, _ = run_scenario(load_scenario("global-start"), tmp_path, progress=False)
    ours = [row for row in summary["runs"] if row["variant"].endswith("/ekf-icp")]
    assert len(ours) == 40
    localized = np.array([row["localized_after_s"] is not None and row["localized_after_s"] <= 3.0 for row in ours])
    assert localized.mean() >= 0.95


def test_map_mismatch_both_variants_within_3cm(tmp_path):
    summary, _ = run_scenario(load_scenario("map-mismatch"), tmp_path, progress=False)
    for entry in summary["variants"]:
        assert entry["ate_rmse_m_max"] <= 0.03, entry["variant"]
