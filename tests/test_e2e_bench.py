"""Smoke tests of `lumos bench` (tiny budgets: speed is measured by the commands, not here)."""

from __future__ import annotations

import json

from _helpers import lumos


def test_bench_fit_reports_lumos_and_the_numpy_baseline():
    res = lumos("bench", "fit", "--dims", "17,40", "--repeats", "1", "--json", timeout=300)
    assert res.returncode == 0, res.stderr
    r = json.loads(res.stdout)
    assert [row["d_t"] for row in r["rows"]] == [17, 40]
    for row in r["rows"]:
        assert row["lumos_fit_ms"] > 0 and row["numpy_lstsq_ms"] > 0
        assert row["equations"] == 2 * (row["d_t"] + 1)


def test_bench_rejects_zero_repeats():
    res = lumos("bench", "fit", "--repeats", "0", timeout=60)
    assert res.returncode == 2 and res.stderr.startswith("lumos: error: ") and "--repeats" in res.stderr


def test_bench_ingest_reports_all_three_paths_on_the_same_bytes():
    # small batches, many of them: the iceoryx2 path must deliver every one in order (the
    # bench fails on a gap), which is what the handshake before the first send is for
    for _ in range(3):
        res = lumos("bench", "ingest", "--steps", "2", "--worlds", "4", "--batches", "500", "--repeats", "1", "--json",
                    timeout=120)
        assert res.returncode == 0, res.stderr
        r = json.loads(res.stdout)
        assert r["batch_floats"] == 2 * 4 * 17 and r["batches"] == 500
        assert [row["fraction_of_memcpy"] for row in r["rows"]][0] == 1.0
        for row in r["rows"]:
            assert row["gb_per_s"] > 0


def test_bench_ingest_refuses_a_batch_over_the_wire_limit():
    res = lumos("bench", "ingest", "--worlds", "100000", timeout=60)
    assert res.returncode == 2 and "MAX_BATCH_ELEMS" in res.stderr and res.stderr.count("\n") == 1


def test_bench_deploy_script_runs_every_loop_on_a_tiny_budget(tmp_path):
    # sim_bridge/scripts/bench_deploy.py: the socket baseline and every lumos wait mode on
    # the same seeds; a smoke test of the script, not a measurement.
    import json
    import subprocess
    import sys

    from _helpers import BIN, ROOT
    out = tmp_path / "lat.json"
    res = subprocess.run([sys.executable, str(ROOT / "sim_bridge/scripts/bench_deploy.py"), "--task", "rotated-swimmer",
                          "--steps", "60", "--episode-steps", "30", "--repeats", "1", "--out", str(out)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT, env=dict(__import__("os").environ, LUMOS_BIN=str(BIN)))
    assert res.returncode == 0, res.stderr
    r = json.loads(out.read_text())
    assert set(r["summary"]) >= {"socket", "lumos_spin", "lumos_polite", "ratio_socket_over_lumos_spin",
                                 "ratio_socket_over_lumos_polite"}
    for mode in ("spin", "polite"):
        run = r["runs"][f"lumos_{mode}"][0]
        assert run["whole_loop"]["count"] == 60 and run["runtime_hop"]["count"] == 60
    # the same seeds and policy: the loops' returns agree
    returns = {k: v[0]["return_mean"] for k, v in r["runs"].items() if k.startswith("lumos_")}
    assert returns["lumos_spin"] == returns["lumos_polite"], returns
    assert "cpus (" in r["machine"]
    probe = r["summary"]["host_probe"]
    assert len(probe["per_repeat_us"]) == 1 and probe["per_repeat_us"][0] > 0
    assert probe["max_over_min"] == 1.0 and probe["spearman_vs_socket_whole_p50"] is None
    # every run records the host's steal time during it (Linux /proc/stat)
    for runs in r["runs"].values():
        f = runs[0]["host_steal_fraction"]
        assert f is not None and 0.0 <= f <= 1.0, f
    assert r["summary"]["host_steal"]["spearman_vs_lumos_spin_hop_p99"] is None


def test_bench_deploy_rank_correlation_averages_ties():
    # steal fractions are often exactly 0: tied values share the mean of their ranks
    import sys

    from _helpers import ROOT
    sys.path.insert(0, str(ROOT / "sim_bridge/scripts"))
    import bench_deploy
    assert list(bench_deploy.average_ranks([0.0, 0.0, 1.0, 0.0, 2.0])) == [1.0, 1.0, 3.0, 1.0, 4.0]
    assert abs(bench_deploy.spearman([0.0, 0.0, 1.0], [1.0, 2.0, 3.0]) - 0.75 ** 0.5) < 1e-12
    assert bench_deploy.spearman([3.0, 2.0, 1.0], [1.0, 2.0, 3.0]) == -1.0
    assert bench_deploy.spearman([0.0, 0.0, 0.0], [1.0, 2.0, 3.0]) is None
