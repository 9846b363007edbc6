"""`sanex run`: one experiment from the command line into a DuckDB file."""

import json
import subprocess

import duckdb
import pytest

from engine.records import PAIRS_SCHEMA


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["baseline", "pca", "autoencoder", "uniform", "max_speed", "pink", "ou"])
def test_a_short_run_writes_one_row_per_decision_step(tmp_path, sanex_cmd, variant):
    db = tmp_path / "runs.duckdb"
    proc = subprocess.run(
        [sanex_cmd, "run", "--variant", variant, "--episodes", "3", "--steps", "7", "--seed", "0", "--db", str(db)],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    con = duckdb.connect(str(db), read_only=True)
    columns = [r[0] for r in con.execute("DESCRIBE pairs").fetchall()]
    assert columns == PAIRS_SCHEMA.names
    assert con.execute("SELECT count(*), count(DISTINCT episode) FROM pairs").fetchall() == [(21, 3)]
    assert con.execute("SELECT count(*) FROM control_steps").fetchall() == [(21 * 20,)]
    status, variant_, config_hash, versions = con.execute(
        "SELECT status, variant, config_hash, package_versions FROM runs"
    ).fetchall()[0]
    assert (status, variant_) == ("succeeded", variant) and len(config_hash) == 64
    assert "torch" in json.loads(versions)


@pytest.mark.slow
def test_the_run_goes_through_the_job_managers_episode_loop_as_a_service_slots_does(tmp_path, sanex_cmd):
    """One attempt held by "cli", ended succeeded; each stored episode's event carries the job
    manager's per-episode metrics, as a served run's do."""
    db = tmp_path / "runs.duckdb"
    proc = subprocess.run(
        [sanex_cmd, "run", "--variant", "uniform", "--episodes", "2", "--steps", "3", "--db", str(db), "--quiet"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    con = duckdb.connect(str(db), read_only=True)
    assert con.execute("SELECT attempt, worker, outcome FROM attempts").fetchall() == [(1, "cli", "succeeded")]
    episodes = [
        json.loads(d) for (d,) in con.execute("SELECT data FROM events WHERE kind = 'episode' ORDER BY id").fetchall()
    ]
    assert [(e["episode"], e["episodes_done"], e["worker"]) for e in episodes] == [(0, 1, "cli"), (1, 2, "cli")]
    assert all({"joint_grid_cells", "ee_voxels", "mean_abs_action_deg_s"} <= e.keys() for e in episodes)


@pytest.mark.slow
def test_a_config_file_sets_any_field(tmp_path, sanex_cmd):
    config = tmp_path / "c.json"
    config.write_text(json.dumps({"episodes": 2, "steps_per_episode": 4, "velocity_limit_deg_s": 5.0}))
    db = tmp_path / "r.duckdb"
    proc = subprocess.run(
        [sanex_cmd, "run", "--variant", "max_speed", "--config", str(config), "--db", str(db), "--quiet"],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    con = duckdb.connect(str(db), read_only=True)
    assert con.execute("SELECT count(*), max(abs(a1)) FROM pairs").fetchall()[0][0] == 8
    assert con.execute("SELECT max(abs(a1)) FROM pairs").fetchall()[0][0] == pytest.approx(0.0872664626, rel=1e-9)


@pytest.mark.slow
def test_search_flag_picks_the_lean_search_and_episodes_record_the_worker_memory(tmp_path, sanex_cmd):
    db = tmp_path / "lean.duckdb"
    proc = subprocess.run(
        [
            sanex_cmd,
            "run",
            "--variant",
            "pca",
            "--episodes",
            "2",
            "--steps",
            "6",
            "--search",
            "lean",
            "--db",
            str(db),
            "--quiet",
        ],
        capture_output=True,
        text=True,
    )
    assert proc.returncode == 0, proc.stderr
    con = duckdb.connect(str(db), read_only=True)
    assert json.loads(con.execute("SELECT config FROM runs").fetchall()[0][0])["search"] == "lean"
    # Episode 1 searched (6 pairs > latent_dim fit a PCA); the lean search always runs its 50 iterations.
    assert con.execute("SELECT DISTINCT stop_reason FROM pairs WHERE episode = 1").fetchall() == [("maxiter",)]
    peaks = [r[0] for r in con.execute("SELECT peak_rss_mb FROM episodes ORDER BY episode").fetchall()]
    assert len(peaks) == 2 and 100 < peaks[0] <= peaks[1] < 4096  # torch and PyBullet are loaded: > 100 MiB
    bad = subprocess.run(
        [sanex_cmd, "run", "--variant", "pca", "--search", "cmaes", "--db", str(tmp_path / "no.duckdb")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2 and "--search" in bad.stderr and not (tmp_path / "no.duckdb").exists()


@pytest.mark.parametrize(
    "args, field",
    [
        (["--variant", "nope"], "variant"),
        (["--variant", "pca", "--episodes", "0"], "episodes"),
        (["--variant", "pca", "--steps", "-3"], "steps_per_episode"),
        (["--variant", "pca", "--episodes", "many"], "--episodes"),
    ],
)
def test_bad_input_exits_2_naming_the_field_and_writes_nothing(tmp_path, sanex_cmd, args, field):
    db = tmp_path / "r.duckdb"
    proc = subprocess.run([sanex_cmd, "run", *args, "--db", str(db)], capture_output=True, text=True)
    assert proc.returncode == 2
    assert field in proc.stderr
    assert not db.exists()


@pytest.mark.parametrize(
    "config, field",
    [
        ({"kde_bandwidth": "nan"}, "kde_bandwidth"),
        ({"velocity_limit_deg_s": 0}, "velocity_limit_deg_s"),
        ({"no_such_field": 1}, "no_such_field"),
        ({"seed": True}, "seed"),
        ({"cma_popsize": 1.5}, "cma_popsize"),
        ({"noise_beta": 4}, "noise_beta"),
        ({"ou_theta": "slow"}, "ou_theta"),
        ({"ou_dt": 0}, "ou_dt"),
        ({"episodes": "3"}, "episodes"),  # strict, as an HTTP body: a string is no number
        ({"kde_bandwidth": "0.5"}, "kde_bandwidth"),
        ({"standardize": 1}, "standardize"),  # nor a number a boolean
    ],
)
def test_a_bad_config_file_exits_2(tmp_path, sanex_cmd, config, field):
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config).replace('"nan"', "NaN"))
    db = tmp_path / "r.duckdb"
    proc = subprocess.run(
        [sanex_cmd, "run", "--variant", "pca", "--config", str(path), "--db", str(db)], capture_output=True, text=True
    )
    assert proc.returncode == 2 and field in proc.stderr, proc.stderr
    assert not db.exists()
