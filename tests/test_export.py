"""Datasets of runs through a real `sanex serve` and the CLI: Minari datasets that minari reads back,
Hugging Face datasets that `datasets` loads through their card, each with the numbers DuckDB holds;
the zip of GET /runs/{id}/dataset; and bad input refused with nothing written."""

from __future__ import annotations

import io
import json
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import yaml

from engine.config import ExperimentConfig
from engine.gym_env import ENV_ID
from engine.records import COLUMN_DOCS, DQ, EE, A, Q
from service.artifacts.datasets import by_episode, dataset_path, minari_id, write_shards
from service.artifacts.downloads import zip_stream
from storage.catalog import Catalog
from tests.helpers.server import SANEX, wait_experiment

CONFIG = {"episodes": 2, "steps_per_episode": 5}
VARIANTS = ["pca", "baseline"]  # one with the search's log density, one without


def export(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([SANEX, "export", *args], capture_output=True, text=True, timeout=300)


def tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def exported(serve, tmp_path_factory):
    """An experiment of two tiny runs exported by `sanex export` in both formats and one run's
    datasets downloaded as zips; then the service stops and DuckDB's tables are read."""
    root = tmp_path_factory.mktemp("export")
    server = serve(root / "data", workers=2)
    with server.client() as c:
        exp = c.post("/experiments", json={"variants": VARIANTS, "seeds": [0], "config": CONFIG}).json()
        exp = wait_experiment(c, exp["id"])
        assert exp["status"] == "succeeded"
        runs = {r["variant"]: r for r in exp["runs"]}
        for format in ("minari", "hf"):
            proc = export(exp["id"], "--format", format, "-o", str(root / format), "--url", server.url)
            assert proc.returncode == 0, proc.stderr
            response = c.get(f"/runs/{runs['pca']['id']}/dataset", params={"format": format})
            assert response.status_code == 200 and response.headers["content-type"] == "application/zip"
            (root / f"{format}.zip").write_bytes(response.content)
    server.stop()
    catalog = Catalog(server.data_dir / "sanex.duckdb", read_only=True)
    try:
        tables = {r["id"]: (catalog.pairs_table(r["id"]), catalog.control_steps_table(r["id"])) for r in runs.values()}
    finally:
        catalog.close()
    return {"root": root, "experiment": exp, "runs": runs, "tables": tables, "db": server.data_dir / "sanex.duckdb"}


def columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(c).to_numpy(zero_copy_only=False) for c in names])


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_each_run_is_a_minari_dataset_with_the_numbers_duckdb_holds(exported, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(exported["root"] / "minari"))
    for run in exported["runs"].values():
        pairs, control = exported["tables"][run["id"]]
        dataset = minari.load_dataset(minari_id(run["id"]))
        assert dataset.total_episodes == CONFIG["episodes"] and dataset.total_steps == pairs.num_rows
        m = CONFIG["steps_per_episode"]
        for episode in dataset.iterate_episodes():
            rows = pairs.filter(pc.equal(pairs["episode"], episode.id))
            trajectory = control.filter(pc.equal(control["episode"], episode.id))
            last = trajectory.slice(trajectory.num_rows - 1)
            assert episode.observations.shape == (m + 1, 14) and episode.actions.shape == (m, 7)
            np.testing.assert_array_equal(episode.observations[:-1], columns(rows, Q + DQ))
            np.testing.assert_array_equal(episode.observations[-1], columns(last, Q + DQ)[0])  # the final state
            np.testing.assert_array_equal(episode.actions, columns(rows, A))
            np.testing.assert_array_equal(episode.rewards, np.zeros(m))
            assert not episode.terminations.any() and episode.truncations.tolist() == [False] * (m - 1) + [True]
            np.testing.assert_array_equal(episode.infos["end_effector"][:-1], columns(rows, EE))
            assert np.isnan(episode.infos["end_effector"][-1]).all()
            log_density = rows.column("log_density").to_numpy(zero_copy_only=False)
            np.testing.assert_array_equal(episode.infos["log_density"], [*log_density, np.nan])
        searched = pairs.column("log_density").null_count < pairs.num_rows
        assert searched == (run["variant"] == "pca")
        assert dataset.spec.dataset_id == minari_id(run["id"]) and minari_id("").startswith(ENV_ID.split("-v")[0])
        metadata = dataset.storage.metadata
        assert metadata["env_id"] == ENV_ID == dataset.spec.env_spec.id
        assert metadata["config"] == run["config"] == dataset.spec.env_spec.kwargs
        assert (metadata["seed"], metadata["code_version"]) == (run["seed"], run["code_version"])
        assert metadata["variant"] == run["variant"] and "Overlöper" in metadata["citation"]


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_the_recovered_environment_replays_a_minari_episode_bit_for_bit(exported, monkeypatch):
    import minari

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(exported["root"] / "minari"))
    dataset = minari.load_dataset(minari_id(exported["runs"]["pca"]["id"]))
    episode = next(iter(dataset.iterate_episodes([1])))
    env = dataset.recover_environment()
    try:
        observation, _ = env.reset(seed=0)
        replayed = [observation] + [env.step(action)[0] for action in episode.actions]
    finally:
        env.close()
    np.testing.assert_array_equal(np.array(replayed), episode.observations)


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_each_run_is_a_hugging_face_dataset_its_card_loads_with_the_numbers_duckdb_holds(
    exported, tmp_path, monkeypatch
):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    import datasets

    for run in exported["runs"].values():
        directory = exported["root"] / "hf" / run["id"]
        for name, table in zip(("pairs", "control_steps"), exported["tables"][run["id"]], strict=True):
            loaded = datasets.load_dataset(str(directory), name, split="train", cache_dir=str(tmp_path / "cache"))
            assert loaded.with_format("arrow")[:].equals(table), name
        card = (directory / "README.md").read_text()
        _, front, body = card.split("---\n", 2)
        configs = yaml.safe_load(front)["configs"]
        assert [(c["config_name"], c["data_files"][0]["path"]) for c in configs] == [
            ("pairs", "data/pairs/*.parquet"),
            ("control_steps", "data/control_steps/*.parquet"),
        ]
        for name in exported["tables"][run["id"]][1].schema.names + ["a1", "ee_z", "log_density"]:
            assert f"| `{name}` |" in body and COLUMN_DOCS[name] in body, name
        config = json.loads(body.split("```json\n", 1)[1].split("```", 1)[0])
        assert config == run["config"] and ExperimentConfig(**config).seed == run["seed"]
        assert f"Seed {run['seed']}" in body and run["code_version"] in body and "@thesis{" in body


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_the_dataset_zip_unpacks_to_what_sanex_export_wrote(exported, tmp_path):
    run_id = exported["runs"]["pca"]["id"]
    for format in ("minari", "hf"):
        with zipfile.ZipFile(exported["root"] / f"{format}.zip") as archive:
            assert archive.testzip() is None
            archive.extractall(tmp_path / format)
        where = dataset_path(run_id, format)
        written = tree(exported["root"] / format / where)
        assert tree(tmp_path / format) == {f"{where.as_posix()}/{name}": data for name, data in written.items()}


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_a_duckdb_file_exports_the_same_datasets_and_a_full_directory_needs_force(exported, tmp_path):
    exp_id, root = exported["experiment"]["id"], exported["root"]
    for format in ("minari", "hf"):
        out = tmp_path / format
        proc = export(exp_id, "--format", format, "-o", str(out), "--db", str(exported["db"]))
        assert proc.returncode == 0, proc.stderr
        assert tree(out) == tree(root / format)
        before = tree(out)
        refused = export(exp_id, "--format", format, "-o", str(out), "--db", str(exported["db"]))
        assert refused.returncode == 2 and "not empty" in refused.stderr and tree(out) == before
        (out / "other.txt").write_text("kept")
        forced = export(exp_id, "--format", format, "-o", str(out), "--db", str(exported["db"]), "--force")
        assert forced.returncode == 0, forced.stderr
        assert tree(out) == {**before, "other.txt": b"kept"}


@pytest.mark.slow  # the module's experiment, or a service and the CLI's runs
def test_bad_exports_are_refused_and_write_nothing(serve, tmp_path):
    server = serve(tmp_path / "data", workers=0)  # what is submitted stays queued: nothing stored
    with server.client() as c:
        exp = c.post("/experiments", json={"variants": ["baseline"], "seeds": [0], "config": CONFIG}).json()
        run_id = exp["runs"][0]["id"]
        for params in ({"format": "xml"}, {}):
            response = c.get(f"/runs/{run_id}/dataset", params=params)
            assert response.status_code == 422 and response.json()["detail"][0]["loc"] == ["query", "format"]
        assert c.get("/runs/run_nope/dataset", params={"format": "hf"}).status_code == 404
        response = c.get(f"/runs/{run_id}/dataset", params={"format": "minari"})
        assert response.status_code == 409 and "no stored episode" in response.json()["detail"]
    out = tmp_path / "out"
    for args, code, message in [
        ((run_id, "--format", "xml"), 2, "--format"),
        (("run_nope", "--format", "hf"), 2, "run_nope"),
        (("exp_nope", "--format", "minari"), 2, "exp_nope"),
        ((run_id, "--format", "hf"), 1, "no stored episode"),
        ((exp["id"], "--format", "minari"), 1, "no stored episode"),
    ]:
        proc = export(*args, "-o", str(out), "--url", server.url)
        assert proc.returncode == code and message in proc.stderr, (args, proc.stderr)
        assert not out.exists()
    (tmp_path / "file").write_text("")
    proc = export(run_id, "--format", "hf", "-o", str(tmp_path / "file"), "--url", server.url, "--force")
    assert proc.returncode == 2 and "not a directory" in proc.stderr


def test_batches_regroup_by_episode_and_shard_and_zip_as_written(tmp_path):
    episodes = pa.array(np.repeat(np.arange(4, dtype=np.int32), 3))
    table = pa.table({"episode": episodes, "x": np.arange(12.0)})
    batches = table.to_batches(max_chunksize=5)  # boundaries inside and between batches
    grouped = list(by_episode(batches))
    assert [t.column("episode").to_pylist() for t in grouped] == [[e] * 3 for e in range(4)]
    assert pa.concat_tables(grouped).equals(table)
    rows = write_shards(pa.RecordBatchReader.from_batches(table.schema, batches), tmp_path / "shards", shard_rows=6)
    shards = sorted((tmp_path / "shards").iterdir())
    assert rows == 12 and [p.name for p in shards] == ["train-00000.parquet", "train-00001.parquet"]
    assert pa.concat_tables([pq.read_table(p) for p in shards]).equals(table)
    empty = write_shards(pa.RecordBatchReader.from_batches(table.schema, []), tmp_path / "empty")
    assert empty == 0 and pq.read_table(tmp_path / "empty" / "train-00000.parquet").schema == table.schema
    archive = zipfile.ZipFile(io.BytesIO(b"".join(zip_stream(tmp_path))))
    assert archive.testzip() is None
    assert {n: archive.read(n) for n in archive.namelist()} == tree(tmp_path)
