"""A run's data as the datasets offline-RL tools read: a Minari dataset, or a Hugging Face dataset.

One dataset per run, written under a root directory at the path ``dataset_path`` names, so that
the datasets of several runs share one root (``sanex export``, ``GET /runs/{id}/dataset``):

* ``minari``: the root is a Minari datasets directory (``MINARI_DATASETS_PATH``), the dataset
  ``sanex/KukaIiwaExplore/<run id>-v0`` in Minari's Arrow format. An episode of M decision steps
  holds M + 1 observations (the 14-D state S_0..S_M; S_M is the state after the last action, its
  last control step's measured q and dq), M actions (rad/s), zero rewards, no termination and a
  truncation at its last step, as ``sanex/KukaIiwaExplore-v0`` (engine/gym_env.py) gives them.
  ``infos[k]`` belongs to observation k: the end-effector position there (m) and the search's
  log density of the pair chosen from it, NaN where nothing is stored (the final state's, and
  every log density of a variant without a search). The metadata names the environment (its
  spec carries the run's config), the config, seed, code version and the thesis.
* ``hf``: ``<run id>/`` holds Parquet shards of the stored pairs and control steps, as DuckDB
  holds them, and a dataset card (README.md) whose front matter names the two configs for
  ``datasets.load_dataset(<run id>/, "pairs")``; the card lists the columns with their units
  (engine.records.COLUMN_DOCS), the config, the seed, the provenance and the citation.

Only the episodes stored when the export starts are written (a run still going keeps adding).
Minari is an optional dependency (``pip install 'sanex[minari]'``), imported only here when a
Minari dataset is written; a Hugging Face dataset needs nothing beyond pyarrow.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_args

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from engine.config import ExperimentConfig
from engine.records import COLUMN_DOCS, DQ, EE, A, Q, described
from engine.variants import LABELS

if TYPE_CHECKING:
    from storage.catalog import Catalog, RunRecord

ExportFormat = Literal["minari", "hf"]
FORMATS: tuple[str, ...] = get_args(ExportFormat)
MINARI_NAMESPACE = "sanex/KukaIiwaExplore"  # the environment's id without its version
MINARI_VERSION = 0  # the dataset version in its id; a run's data never changes once stored
MINARI_FORMAT = "arrow"  # Minari's storage format (its default, HDF5, needs h5py)
SHARD_ROWS = 1_000_000  # rows per Parquet shard: a thesis-size run's control steps (200 x 200 x 20) fit one
HF_CONFIGS = {  # config name: what a row is
    "pairs": "one row per decision step: the state, the action chosen, the end effector and the search",
    "control_steps": "one row per control step: the blended trajectory (Eq. 4.1) the arm followed",
}
INFO_DOCS = {
    "end_effector": "end-effector x, y, z position at this observation in the world frame, m (NaN: not stored)",
    "log_density": COLUMN_DOCS["log_density"] + ", for the pair chosen at this observation (NaN: none)",
}
THESIS = (
    "Phillip Johann Overlöper, An exploration scheme based on the state-action novelty in continuous "
    "state-action space, bachelor thesis, University of Lübeck, 2020"
)
CITATION = """@thesis{overloeper2020exploration,
  author = {Overlöper, Phillip Johann},
  title  = {An exploration scheme based on the state-action novelty in continuous state-action space},
  type   = {Bachelor's thesis},
  school = {University of Lübeck},
  year   = {2020}
}"""


class MinariMissing(RuntimeError):
    """Minari is not installed, so no Minari dataset can be written."""


def dataset_path(run_id: str, format: str) -> Path:
    """Where a run's dataset lives under the export root."""
    return Path(minari_id(run_id)) if format == "minari" else Path(run_id)


def minari_id(run_id: str) -> str:
    return f"{MINARI_NAMESPACE}/{run_id}-v{MINARI_VERSION}"


def write(catalog: Catalog, run: RunRecord, format: str, root: Path) -> Path:
    """Write ``run``'s dataset in ``format`` under ``root``; returns its directory. The run has a
    stored episode (the caller's check: an empty dataset is refused, not written)."""
    writer = write_minari if format == "minari" else write_hf
    return writer(catalog, run, root)


# -- Minari ---------------------------------------------------------------------------------------
def by_episode(batches: Iterable[pa.RecordBatch]) -> Iterator[pa.Table]:
    """Record batches ordered by episode, regrouped into one table per episode."""
    pending: list[pa.RecordBatch] = []
    current = None
    for batch in batches:
        episodes = batch.column("episode").to_numpy()
        cuts = [0, *(np.flatnonzero(np.diff(episodes)) + 1).tolist(), len(episodes)]
        for lo, hi in zip(cuts, cuts[1:], strict=False):
            if hi == lo:
                continue
            if pending and episodes[lo] != current:
                yield pa.Table.from_batches(pending)
                pending = []
            current = episodes[lo]
            pending.append(batch.slice(lo, hi - lo))
    if pending:
        yield pa.Table.from_batches(pending)


def _columns(table: pa.Table, names: list[str]) -> np.ndarray:
    return np.column_stack([table.column(c).to_numpy() for c in names])


def minari_episode(pairs: pa.Table, final_state: np.ndarray) -> dict[str, Any]:
    """One episode's fields of a Minari ``EpisodeBuffer``, from its stored pairs (M rows, in step
    order) and the state it ended in (14,)."""
    m = pairs.num_rows
    nothing = np.full((1, len(EE)), np.nan)
    log_density = pairs.column("log_density").to_numpy(zero_copy_only=False)  # null: no search, NaN
    return {
        "observations": np.vstack([_columns(pairs, Q + DQ), final_state]),
        "actions": _columns(pairs, A),
        "rewards": np.zeros(m),
        "terminations": np.zeros(m, dtype=bool),
        "truncations": np.arange(m) == m - 1,
        "infos": {
            "end_effector": np.vstack([_columns(pairs, EE), nothing]),
            # a list, not an array: Minari's Arrow storage cannot read a 1-D array info back
            "log_density": [*log_density.tolist(), float("nan")],
        },
    }


def minari_metadata(run: RunRecord, env_id: str, minari_version: str) -> dict[str, Any]:
    """The dataset's metadata: Minari's own keys, then what sanex knows of the run."""
    return {
        "dataset_id": minari_id(run.id),
        "minari_version": minari_version,
        "algorithm_name": f"sanex {run.variant} ({LABELS[run.variant]})",
        "author": {"sanex"},
        "description": (
            f"The stored episodes of sanex run {run.id}: the {LABELS[run.variant]} strategy, seed {run.seed}, "
            f"exploring the joint space of a KUKA LBR iiwa 7 in PyBullet ({env_id}) as in {THESIS}. "
            "Rewards are zero: the exploration has none."
        ),
        "env_id": env_id,
        "run_id": run.id,
        "experiment_id": run.experiment_id,
        "variant": run.variant,
        "seed": run.seed,
        "config": run.config,
        "config_hash": run.config_hash,
        "code_version": run.code_version,
        "package_versions": run.package_versions,
        "infos": INFO_DOCS,
        "citation": CITATION,
    }


def write_minari(catalog: Catalog, run: RunRecord, root: Path) -> Path:
    try:
        import minari
        from minari.data_collector import EpisodeBuffer
        from minari.dataset.minari_storage import MinariStorage
    except ImportError as exc:
        raise MinariMissing("Minari is not installed: pip install 'sanex[minari]'") from exc
    from engine.gym_env import ENV_ID, KukaIiwaExploreEnv, env_spec

    config = ExperimentConfig(**run.config)
    env = KukaIiwaExploreEnv(**run.config)  # its spaces: the box of the joint limits needs the URDF
    spaces = {"observation_space": env.observation_space, "action_space": env.action_space}
    env.close()
    directory = root.resolve() / dataset_path(run.id, "minari")  # Minari's sizes go wrong on a relative path
    (directory / "data").mkdir(parents=True)
    storage = MinariStorage.new(directory / "data", **spaces, env_spec=env_spec(config), data_format=MINARI_FORMAT)
    storage.update_metadata(minari_metadata(run, ENV_ID, minari.__version__))
    last = run.episodes_done - 1
    ends = catalog.episode_ends(run.id, last)
    buffers = (
        EpisodeBuffer(id=episode, **minari_episode(pairs, final_state))
        for episode, final_state, pairs in zip(
            ends.column("episode").to_pylist(),
            _columns(ends, Q + DQ),
            by_episode(catalog.pairs_reader(run.id, None, last)),
            strict=True,
        )
    )
    storage.update_episodes(buffers)  # one episode at a time, as the generator reads them
    return directory


# -- Hugging Face ---------------------------------------------------------------------------------
def write_shards(reader: pa.RecordBatchReader, directory: Path, shard_rows: int = SHARD_ROWS) -> int:
    """The record batches as Parquet files ``train-00000.parquet``, ... of about ``shard_rows``
    rows each (whole batches) in ``directory``; returns the row count."""
    directory.mkdir(parents=True)
    writer: pq.ParquetWriter | None = None
    rows = in_shard = shards = 0
    try:
        for batch in reader:
            if writer is None:
                writer = pq.ParquetWriter(directory / f"train-{shards:05d}.parquet", reader.schema)
                shards += 1
            writer.write_batch(batch)
            rows += batch.num_rows
            in_shard += batch.num_rows
            if in_shard >= shard_rows:
                writer.close()
                writer, in_shard = None, 0
        if shards == 0:  # no rows: one empty shard keeps the schema
            pq.write_table(reader.schema.empty_table(), directory / "train-00000.parquet")
    finally:
        if writer is not None:
            writer.close()
    return rows


def dataset_card(run: RunRecord, tables: dict[str, tuple[pa.Schema, int]]) -> str:
    """The README.md of a run's Hugging Face dataset: front matter naming its configs (each
    config's Parquet shards under data/), then the run, its columns with their units, its
    config and seed, its provenance and the citation. ``tables``: config -> (schema, rows)."""
    front = [
        "---",
        f'pretty_name: "sanex run {run.id}: {LABELS[run.variant]}, seed {run.seed}"',
        "task_categories:",
        "- robotics",
        "tags:",
        "- reinforcement-learning",
        "- exploration",
        "- pybullet",
        "- kuka-iiwa",
        "configs:",
    ]
    for i, name in enumerate(tables):
        front += [f"- config_name: {name}"] + (["  default: true"] if i == 0 else [])
        front += ["  data_files:", "  - split: train", f"    path: data/{name}/*.parquet"]
    front.append("---")
    config = ExperimentConfig(**run.config)
    body = [
        f"# sanex run {run.id}",
        "",
        f"The {LABELS[run.variant]} strategy (`{run.variant}`), seed {run.seed}: {run.episodes_done} stored "
        f"episodes of {config.steps_per_episode} decision steps of a KUKA LBR iiwa 7 in PyBullet exploring its "
        f"joint space, as in {THESIS}."
        + (f" Experiment `{run.experiment_id}`." if run.experiment_id else "")
        + " The environment is the Gymnasium environment `sanex/KukaIiwaExplore-v0` of sanex "
        "(`engine/gym_env.py`) with the config below.",
        "",
        "```python",
        "import datasets",
        f'pairs = datasets.load_dataset("{run.id}", "pairs", split="train")  # this directory',
        "```",
        "",
        "## Configs",
        "",
    ]
    body += [f"- `{name}` ({rows} rows): {HF_CONFIGS[name]}" for name, (_, rows) in tables.items()]
    for name, (schema, _) in tables.items():
        body += ["", f"## Columns of `{name}`", "", "| column | type | what, unit |", "|---|---|---|"]
        body += [f"| `{f.name}` | {f.type} | {COLUMN_DOCS.get(f.name, '')} |" for f in schema]
    body += [
        "",
        "## Config",
        "",
        f"The run's config (`engine/config.py`; hash `{run.config_hash}`):",
        "",
        "```json",
        json.dumps(run.config, indent=2),
        "```",
        "",
        "## Seeds",
        "",
        f"Seed {run.seed} (`seed` in the config) seeds everything the run draws; the physics draws nothing. "
        "What is deterministic, and where the thesis leaves choices open, is in sanex's docs/fidelity.md.",
        "",
        "## Provenance",
        "",
        f"Code version `{run.code_version}`; packages: "
        + ", ".join(f"{k} {v}" for k, v in sorted(run.package_versions.items()))
        + ".",
        "",
        "## Citation",
        "",
        "```bibtex",
        CITATION,
        "```",
        "",
    ]
    return "\n".join(front + body)


def write_hf(catalog: Catalog, run: RunRecord, root: Path) -> Path:
    directory = root / dataset_path(run.id, "hf")
    last = run.episodes_done - 1
    tables = {}
    for name, read in (("pairs", catalog.pairs_reader), ("control_steps", catalog.control_steps_reader)):
        reader = described(read(run.id, None, last))
        tables[name] = (reader.schema, write_shards(reader, directory / "data" / name))
    (directory / "README.md").write_text(dataset_card(run, tables))
    return directory
