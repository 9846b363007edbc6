"""The compressions of a 21-D (state, action) pair to 5 dimensions, made as the thesis made them:
Variant II's PCA with sklearn (A.5, thesis.txt:718-725), Variant I's autoencoder with torch
(A.4, thesis.txt:700-716). Both first apply the standardisation of the config's ``standardize``
(not in the thesis, off by default: the thesis compresses the raw pairs).
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.decomposition import PCA
from torch import nn

from engine.config import PAIR_DIM, ExperimentConfig


class Standardisation:
    """z-score per column on the pairs it was fitted on (a column without spread is only centred);
    the identity when the config's ``standardize`` is off."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled
        self.mean, self.scale = np.zeros(PAIR_DIM), np.ones(PAIR_DIM)

    def fit(self, pairs: np.ndarray) -> None:
        if self.enabled:
            std = pairs.std(axis=0)
            self.mean, self.scale = pairs.mean(axis=0), np.where(std > 0, std, 1.0)

    def __call__(self, pairs: np.ndarray) -> np.ndarray:
        return (pairs - self.mean) / self.scale if self.enabled else pairs


class PCACompression:
    """sklearn's PCA with 5 whitened components and svd_solver "auto" (Table A.5, thesis.txt:720-723),
    fitted on ``window``: Variant II fits one at every decision step (Algorithm 4, line 7)."""

    def __init__(self, config: ExperimentConfig, window: np.ndarray) -> None:
        self.standardise = Standardisation(config.standardize)
        self.standardise.fit(window)
        # random_state only seeds the randomized solver, should "auto" ever pick it
        self.pca = PCA(n_components=config.latent_dim, whiten=True, random_state=0)
        self.pca.fit(self.standardise(window))

    def encode(self, pairs: np.ndarray) -> np.ndarray:
        return self.pca.transform(self.standardise(pairs))


class AutoencoderNetwork(nn.Module):
    """21 -> 16 -> 5 -> 16 -> 21, PReLU after each hidden layer (Table A.3, thesis.txt:702-709);
    the code and the output linear (the thesis names no output activation)."""

    def __init__(self, hidden: int, latent: int) -> None:
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(PAIR_DIM, hidden), nn.PReLU(), nn.Linear(hidden, latent))
        self.decoder = nn.Sequential(nn.Linear(latent, hidden), nn.PReLU(), nn.Linear(hidden, PAIR_DIM))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.decoder(self.encoder(x))


class Autoencoder:
    """Variant I's AE (Algorithm 3, line 1, thesis.txt:421): the network initialised from ``seed``,
    and Adam with Table A.4's settings (thesis.txt:713-714)."""

    def __init__(self, config: ExperimentConfig, seed: int) -> None:
        self.config = config
        self.standardise = Standardisation(config.standardize)
        with torch.random.fork_rng(devices=[]):  # the initialisation's draws, not the process's stream
            torch.manual_seed(seed)
            self.net = AutoencoderNetwork(config.ae_hidden, config.latent_dim)
        # fused: torch's one-kernel Adam step (the engine's FusedAdam runs the same kernel)
        self.optimizer = torch.optim.Adam(
            self.net.parameters(),
            lr=config.ae_learning_rate,
            betas=(config.ae_beta1, config.ae_beta2),
            eps=config.ae_eps,
            fused=True,
        )
        self.trained = False

    def train(self, pairs: np.ndarray, seed: int) -> list[float]:
        """Algorithm 3, line 12 (thesis.txt:433): "Train AE on all data points (s, a) in R", for
        20 epochs (thesis.txt:704) of minibatches (of the config's batch size: the thesis names
        none) in an order shuffled from ``seed``, on the mean squared error of the reconstruction.
        Returns the mean loss of each epoch."""
        self.standardise.fit(pairs)
        x = torch.from_numpy(self.standardise(pairs).astype(np.float32))
        generator = torch.Generator().manual_seed(seed)
        loss_fn, batch, losses = nn.MSELoss(), self.config.ae_batch_size, []
        for _ in range(self.config.ae_epochs):
            shuffled = x[torch.randperm(len(x), generator=generator)]
            total = 0.0
            for start in range(0, len(x), batch):
                xb = shuffled[start : start + batch]
                self.optimizer.zero_grad()
                loss = loss_fn(self.net(xb), xb)
                loss.backward()
                self.optimizer.step()
                total += loss.item() * len(xb)
            losses.append(total / len(x))
        self.trained = True
        return losses

    @torch.inference_mode()
    def encode(self, pairs: np.ndarray) -> np.ndarray:
        """AE(s, a) of Algorithm 3, line 8: the encoder's half of the network, in float32."""
        x = torch.from_numpy(self.standardise(pairs).astype(np.float32))
        return self.net.encoder(x).numpy().astype(np.float64)
