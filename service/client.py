"""The HTTP client side of the CLI: submit an experiment and follow it with progress bars."""

from __future__ import annotations

import time
from typing import Any

import httpx

from storage.states import TERMINAL

# Presets of `sanex submit --preset`: the thesis' protocol, and small ones for a first look.
PRESETS: dict[str, dict[str, Any]] = {
    "thesis": {  # Chapter 5 and A.8: 3 variants x 200 episodes x 200 steps; 5 seeds (docs/fidelity.md)
        "name": "thesis",
        "variants": ["baseline", "pca", "autoencoder"],
        "seeds": [0, 1, 2, 3, 4],
        "config": {},
    },
    "quick": {  # all five strategies, 2 seeds, 20 episodes x 50 steps (docs/results.md)
        "name": "quick",
        "variants": ["baseline", "pca", "autoencoder", "uniform", "max_speed"],
        "seeds": [0, 1],
        "config": {"episodes": 20, "steps_per_episode": 50},
    },
    "demo": {  # the README's first command: the smallest look at all five strategies
        "name": "demo",
        "variants": ["baseline", "pca", "autoencoder", "uniform", "max_speed"],
        "seeds": [0],
        "config": {"episodes": 5, "steps_per_episode": 30},
    },
}
POLL_SECONDS = 0.5


class ServiceError(Exception):
    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status


def _detail(response: httpx.Response) -> str:
    try:
        detail = response.json().get("detail")
    except ValueError:
        return response.text
    if isinstance(detail, list):
        return "; ".join(f"{'.'.join(str(p) for p in d.get('loc', [])[1:]) or 'body'}: {d.get('msg')}" for d in detail)
    return str(detail)


def request(client: httpx.Client, method: str, path: str, **kwargs) -> Any:
    response = client.request(method, path, **kwargs)
    if response.status_code >= 400:
        raise ServiceError(response.status_code, _detail(response))
    return response


def submit(client: httpx.Client, body: dict[str, Any]) -> tuple[dict, bool]:
    response = request(client, "POST", "/experiments", json=body)
    return response.json(), response.status_code == 201


def follow(client: httpx.Client, experiment_id: str, show_progress: bool = True) -> dict:
    """Poll until every run has ended, with one progress bar per run."""
    from tqdm import tqdm

    experiment = request(client, "GET", f"/experiments/{experiment_id}").json()
    bars = {
        r["id"]: tqdm(
            total=r["episodes_total"],
            desc=f"{r['variant']:>11} seed {r['seed']}",
            unit="ep",
            position=i,
            leave=True,
            disable=not show_progress,
        )
        for i, r in enumerate(experiment["runs"])
    }
    try:
        while True:
            for run in experiment["runs"]:
                bar = bars[run["id"]]
                bar.update(run["episodes_done"] - bar.n)
                bar.set_postfix_str(run["status"])
            if experiment["status"] in TERMINAL:
                return experiment
            time.sleep(POLL_SECONDS)
            experiment = request(client, "GET", f"/experiments/{experiment_id}").json()
    finally:
        for bar in bars.values():
            bar.close()
